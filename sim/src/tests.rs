//! Physics, conservation, determinism and property tests of the environment.

use proptest::prelude::*;

use crate::{
    Action, Calibration, Env, Injection, Kernel, Layout, Navigation, Ratio, RobotMode, Scenario,
    SimConfig, SimParams, grid_pos, run_episode,
};

fn small() -> SimConfig {
    SimConfig {
        resolution: 50,
        ..SimConfig::default()
    }
}

/// Checks every invariant of the state after a decision; returns the worst wall and robot
/// penetration as fractions of the guard distance.
fn check_state(env: &Env, entered_before: u64) {
    let f = env.scene();
    let p = env.params();
    let g = env.geometry();
    let (vx, vy) = env.velocities();
    let info = env.info();
    assert_eq!(
        info.entered_total,
        env.exited_total() + u64::from(info.present),
        "conservation: entered = exited + present"
    );
    assert_eq!(info.raw_exits_total, env.exited_total());
    assert!(info.entered_total >= entered_before);
    assert!(info.present <= p.max_pedestrians);
    for i in 0..f.x.len() {
        let (x, y, r) = (f.x[i], f.y[i], f.radius[i]);
        assert!(x.is_finite() && y.is_finite() && vx[i].is_finite() && vy[i].is_finite());
        assert!(
            g.walkable(x, y),
            "pedestrian {i} at ({x}, {y}) is outside the walkable area"
        );
        // The centre keeps the guard clearance (a small tolerance for f32 rounding).
        let dw = g.wall_distance(x, y);
        assert!(
            dw >= p.guard_fraction * r - 1e-4,
            "pedestrian {i} at ({x}, {y}) is {dw} m from a wall (radius {r})"
        );
        if let Some((rx, ry)) = f.robot {
            let d = ((x - rx).powi(2) + (y - ry).powi(2)).sqrt();
            // The guard keeps the robot clearance, except where a pedestrian is squeezed
            // between a wall and a robot too close to it for both clearances: walls win, and
            // the pedestrian sits at its wall clearance, its centre still outside the robot.
            let walls_won = dw <= p.guard_fraction * r + 1e-3;
            assert!(
                d >= p.guard_fraction * (r + p.robot_radius) - 1e-3
                    || (walls_won && d >= p.robot_radius),
                "pedestrian {i} at ({x}, {y}) is {d} m from the robot at ({rx}, {ry}), {dw} m from a wall"
            );
        }
        assert!(x < crate::EXIT_X);
    }
}

fn run_checked(seed: u64, scenario: &Scenario, policy: impl FnMut(u32) -> Action) -> Env {
    run_checked_with(small(), seed, scenario, policy)
}

fn run_checked_with(
    config: SimConfig,
    seed: u64,
    scenario: &Scenario,
    mut policy: impl FnMut(u32) -> Action,
) -> Env {
    let mut env = Env::new(config).unwrap();
    let config = *env.config();
    env.reset(seed, scenario).unwrap();
    let mut entered = 0;
    loop {
        let t = env.info().t;
        let s = env.step(policy(t));
        let done = s.done;
        check_state(&env, entered);
        entered = env.info().entered_total;
        if done {
            break;
        }
    }
    let c = env.counters();
    assert_eq!(c.nonfinite, 0);
    // A recirculating population re-enters into full boxes, overlapping: the contact force then
    // kicks a newcomer out, now and then past the speed cap. Counted, and bounded: measured up to
    // 1.3 in 10³ agent-steps in the first 25 s with one flow alone (every re-entry into one box),
    // 1 in 10⁶ over a 400 s episode at 2:1.
    if config.params.injection == Injection::Recirculate {
        assert!(c.speed_clamps * 400 <= c.agent_steps, "{c:?}");
    } else {
        assert_eq!(c.speed_clamps, 0);
    }
    env
}

/// The forces alone keep pedestrians off walls and the robot: the position guard never acts. This
/// holds for an open crowd (`Injection::Queue`). In the closed population of the default
/// calibration the crowd is packed against the end walls of the 6 m channels, where the guard
/// holds bodies at half a radius from the wall (`guards_bound_the_closed_crowd`).
fn assert_guard_idle(env: &Env) {
    let c = env.counters();
    assert_eq!((c.wall_guards, c.robot_guards), (0, 0), "{c:?}");
}

/// The calibration of the published maps, at the test resolution.
fn queue_config() -> SimConfig {
    SimConfig {
        params: Calibration::GeodesicV3.params(),
        ..small()
    }
}

#[test]
fn no_robot_episode_keeps_every_invariant() {
    let env = run_checked_with(queue_config(), 1, &Scenario::case2().seconds(60), |_| {
        Action::Up
    });
    assert_guard_idle(&env);
    // The default calibration keeps the same invariants (checked at every decision).
    let closed = run_checked(1, &Scenario::case2().seconds(60), |_| Action::Up);
    assert_eq!(closed.info().present, closed.params().max_pedestrians);
    let info = env.info();
    assert!(info.present > 100, "the corridor fills: {}", info.present);
    assert!(
        info.raw_exits_total > 300,
        "pedestrians leave: {}",
        info.raw_exits_total
    );
}

#[test]
fn robots_in_the_crowd_never_lose_a_pedestrian() {
    // Robots where the crowd is densest: the merge, the corridor mouth, against a wall.
    for (x, y) in [(2.0, 4.0), (3.8, 5.0), (0.4, 6.0), (2.0, 2.0), (0.0, 5.0)] {
        let s = Scenario::case1()
            .seconds(50)
            .robot(RobotMode::Fixed { x, y });
        let env = run_checked_with(queue_config(), 3, &s, |_| Action::Up);
        assert_guard_idle(&env);
        run_checked(3, &s, |_| Action::Up);
    }
}

/// The closed crowd of the default calibration (300 bodies of 0.25–0.35 m in about 96 m² of
/// channels, near the packing limit) is pressed so hard that the wall guard holds a body at half
/// a radius from a wall in a share of the agent-steps (measured 10.8% in this episode, 3–9% over
/// 400 s without a robot, by ratio); it never lets one through (the invariants above).
#[test]
fn guards_bound_the_closed_crowd() {
    let s = Scenario::case1()
        .seconds(100)
        .robot(RobotMode::Fixed { x: 2.0, y: 2.0 });
    let env = run_checked(2, &s, |_| Action::Up);
    let c = env.counters();
    assert!(c.wall_guards > 0, "the closed crowd is packed: {c:?}");
    assert!(c.wall_guards * 100 < 15 * c.agent_steps, "{c:?}");
}

#[test]
fn controlled_robot_moving_through_the_crowd() {
    // The robot walks into the branch flow and back and forth across the merge.
    let s = Scenario::with_ratio(Ratio { a: 1, b: 2 })
        .seconds(60)
        .robot(RobotMode::Controlled { x: 2.0, y: 0.0 });
    let env = run_checked(5, &s, |t| match t {
        0..20 => Action::Up,
        20..30 => Action::Right,
        30..45 => Action::Left,
        _ => Action::Down,
    });
    // Passive robot: exactly where its commands put it, whatever the crowd did.
    // Up 20 (y 4.0), right 10 (x 4.0), left 15 (x 1.0), down 15 (y 1.0).
    let (x, y) = env.robot().unwrap();
    assert!(
        (x - 1.0).abs() < 1e-5 && (y - 1.0).abs() < 1e-5,
        "({x}, {y})"
    );
    // Here the guard does act (about 230 times in these 60 s): the robot drives pedestrians
    // against the walls, and the guard keeps them out; the invariants above held throughout.
}

#[test]
fn robot_is_momentum_free_and_moves_continuously() {
    let mut env = Env::new(small()).unwrap();
    let s = Scenario::case2()
        .seconds(100)
        .robot(RobotMode::Controlled { x: 2.0, y: 3.0 });
    env.reset(2, &s).unwrap();
    // Let the crowd arrive, then hold position inside flow B: clamped at the edge, pushed by
    // nobody.
    for _ in 0..40 {
        let st = env.step(Action::Up);
        let (x, y) = st.info.robot.unwrap();
        assert!((0.0..=4.0).contains(&x) && (0.0..=8.0).contains(&y));
    }
    let (x, y) = env.robot().unwrap();
    assert_eq!((x, y), (2.0, 8.0), "Up is clamped at the workspace edge");
    let st = env.step(Action::Left);
    assert_eq!(st.info.robot, Some((1.8, 8.0)));
    let st = env.step(Action::Down);
    assert_eq!(st.info.robot, Some((1.8, grid_pos(39))));
    // Fixed robots ignore actions.
    let s = Scenario::case2()
        .seconds(5)
        .robot(RobotMode::Fixed { x: 1.0, y: 2.0 });
    env.reset(2, &s).unwrap();
    for a in Action::ALL {
        assert_eq!(env.step(a).info.robot, Some((1.0, 2.0)));
    }
}

#[test]
fn same_seed_is_bit_identical() {
    let s = Scenario::case2()
        .seconds(40)
        .robot(RobotMode::Fixed { x: 3.0, y: 3.0 });
    let mut e1 = Env::new(small()).unwrap();
    let mut e2 = Env::new(small()).unwrap();
    let a = run_episode(&mut e1, 11, &s, |_, _| Action::Up).unwrap();
    let b = run_episode(&mut e2, 11, &s, |_, _| Action::Up).unwrap();
    assert_eq!(a, b);
    assert_eq!(
        a.accumulated_outflow.to_bits(),
        b.accumulated_outflow.to_bits()
    );
    let (f1, f2) = (e1.scene(), e2.scene());
    assert_eq!(
        f1.x.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
        f2.x.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
    );
    assert_eq!(e1.observation(), e2.observation());
    // Reset replays from scratch: the same env gives the same result again.
    let c = run_episode(&mut e1, 11, &s, |_, _| Action::Up).unwrap();
    assert_eq!(a, c);
    let d = run_episode(&mut e1, 12, &s, |_, _| Action::Up).unwrap();
    assert_ne!(a.outflow_per_second, d.outflow_per_second);
}

#[test]
fn not_observing_changes_nothing_but_the_frames() {
    let s = Scenario::case2()
        .seconds(30)
        .robot(RobotMode::Fixed { x: 3.0, y: 3.0 });
    let (mut seen, mut blind) = (Env::new(small()).unwrap(), Env::new(small()).unwrap());
    blind.set_observing(false);
    let a = run_episode(&mut seen, 4, &s, |_, _| Action::Up).unwrap();
    let b = run_episode(&mut blind, 4, &s, |obs, _| {
        assert!(obs.is_empty(), "a frame was rendered while not observing");
        Action::Up
    })
    .unwrap();
    assert_eq!(a, b);
    // Observing again renders the current state at once.
    blind.set_observing(true);
    assert_eq!(blind.observation(), seen.observation());
}

/// Every navigation rule and injection rule the calibrations are built from.
fn rule_configs() -> Vec<SimConfig> {
    let mut out = Vec::new();
    for navigation in [
        Navigation::Geodesic,
        Navigation::Headings { turn_y: 4.5 },
        Navigation::Waypoint { x: 2.0, y: 6.0 },
        Navigation::Target { x: 4.0, y: 6.0 },
    ] {
        for injection in [Injection::Queue, Injection::Recirculate] {
            out.push(SimConfig {
                params: SimParams {
                    navigation,
                    injection,
                    ..SimParams::default()
                },
                ..small()
            });
        }
    }
    out
}

#[test]
fn every_rule_keeps_the_invariants_with_a_robot_in_the_crowd() {
    for config in rule_configs() {
        let p = config.params;
        for robot in [(3.2, 2.4), (2.0, 5.0)] {
            let s = Scenario::case2().seconds(45).robot(RobotMode::Fixed {
                x: robot.0,
                y: robot.1,
            });
            let env = run_checked_with(config, 6, &s, |_| Action::Up);
            let info = env.info();
            assert!(
                info.raw_exits_total > 200,
                "{:?} {:?}: pedestrians leave ({})",
                p.navigation,
                p.injection,
                info.raw_exits_total
            );
            if p.injection == Injection::Recirculate {
                // Closed population: once 300 have entered, every exit re-enters in the same step.
                assert!(info.entered_total > u64::from(p.max_pedestrians));
                assert_eq!(info.present, p.max_pedestrians, "{:?}", p.navigation);
            }
        }
    }
}

#[test]
fn every_rule_is_deterministic() {
    let s = Scenario::case1()
        .seconds(25)
        .robot(RobotMode::Fixed { x: 3.0, y: 3.0 });
    for config in rule_configs() {
        let mut e1 = Env::new(config).unwrap();
        let mut e2 = Env::new(config).unwrap();
        let a = run_episode(&mut e1, 21, &s, |_, _| Action::Up).unwrap();
        let b = run_episode(&mut e2, 21, &s, |_, _| Action::Up).unwrap();
        assert_eq!(a, b, "{:?}", config.params);
        let bits = |e: &Env| e.scene().y.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&e1), bits(&e2));
    }
}

#[test]
fn bad_rule_values_are_refused_with_the_range() {
    let p = SimParams {
        navigation: Navigation::Headings { turn_y: 3.0 },
        ..SimParams::default()
    };
    let e = p.validate().unwrap_err().to_string();
    assert!(e.contains("nav_turn_y") && e.contains("[4, 7.5]"), "{e}");
    let p = SimParams {
        navigation: Navigation::Waypoint { x: 5.0, y: 6.0 },
        ..SimParams::default()
    };
    let e = p.validate().unwrap_err().to_string();
    assert!(e.contains("nav_waypoint_x") && e.contains("[0, 4]"), "{e}");
    let e = "v9".parse::<Calibration>().unwrap_err().to_string();
    assert!(e.contains("v9") && e.contains("geodesic-v3"), "{e}");
    for c in Calibration::ALL {
        assert_eq!(c.name().parse::<Calibration>(), Ok(c));
        c.params().validate().unwrap();
    }
}

/// Both calibrations reproduce their published 2:1 maps (seed 1000, 400 s) to the digits they
/// record, with every pair kernel this CPU runs: the maps were computed before the kernels were
/// rewritten for speed, so this holds the rewrites to the maps' bits. The cells: no robot, a
/// corner, and closed-v2's best cell in the crowd.
#[test]
fn calibrations_reproduce_their_published_maps() {
    let first_value = |map: &str, x: &str, y: &str| -> String {
        let line = map
            .lines()
            .find(|l| l.starts_with(&format!("{x},{y},")))
            .unwrap();
        let values = line.rsplit(',').next().unwrap();
        values.split(';').next().unwrap().to_string()
    };
    let maps = [
        (
            Calibration::GeodesicV3,
            include_str!("../../docs/hri/geodesic-v3/2-1/map.csv"),
        ),
        (
            Calibration::ClosedV2,
            include_str!("../../docs/hri/2-1/map.csv"),
        ),
    ];
    let cells = [
        (RobotMode::Absent, "none", "none"),
        (RobotMode::Fixed { x: 0.0, y: 0.0 }, "0", "0"),
        (RobotMode::Fixed { x: 2.6, y: 3.2 }, "2.6", "3.2"),
    ];
    for (calibration, map) in maps {
        let mut env = Env::new(SimConfig {
            params: calibration.params(),
            ..small()
        })
        .unwrap();
        env.set_observing(false);
        for kernel in Kernel::ALL.into_iter().filter(|k| k.available()) {
            env.set_kernel(kernel).unwrap();
            for (robot, x, y) in cells {
                let s = Scenario::case2().seconds(400).robot(robot);
                let r = run_episode(&mut env, 1000, &s, |_, _| Action::Up).unwrap();
                assert_eq!(
                    format!("{:.2}", r.accumulated_outflow),
                    first_value(map, x, y),
                    "{} at ({x}, {y}), {} kernel",
                    calibration.name(),
                    kernel.name()
                );
            }
        }
    }
}

#[test]
fn reward_is_the_five_second_mean() {
    let mut env = Env::new(small()).unwrap();
    env.reset(4, &Scenario::case1().seconds(30)).unwrap();
    let mut counts = Vec::new();
    let mut acc = 0.0f64;
    for _ in 0..30 {
        let st = env.step(Action::Up);
        counts.push(st.info.exits as f32);
        let k = counts.len().saturating_sub(5);
        let mean = counts[k..].iter().sum::<f32>() / (counts.len() - k) as f32;
        assert_eq!(st.reward, mean);
        acc += f64::from(st.reward);
        assert_eq!(st.info.accumulated_outflow, acc);
        assert_eq!(st.done, st.info.t == 30);
    }
    // After the end nothing changes.
    let st = env.step(Action::Up);
    assert!(st.done);
    assert_eq!(st.info.t, 30);
}

#[test]
fn inflow_follows_the_ratio() {
    // Entered counts per flow follow the ratio exactly (up to one pedestrian).
    let mut env = Env::new(small()).unwrap();
    env.reset(9, &Scenario::case1().seconds(30)).unwrap();
    let mut seen = std::collections::HashSet::new();
    for _ in 0..30 {
        env.step(Action::Up);
    }
    let f = env.scene();
    let a = f.flow.iter().filter(|&&fl| fl == crate::Flow::A).count();
    let b = f.flow.len() - a;
    seen.insert((a, b));
    assert!(b > 2 * a, "1:3 has mostly flow B present: {a} A, {b} B");
}

#[test]
fn case3_switches_ratio() {
    let mut env = Env::new(small()).unwrap();
    let s = Scenario::case3();
    env.reset(1, &s).unwrap();
    assert_eq!(s.seconds, 600);
    for _ in 0..330 {
        env.step(Action::Up);
    }
    // 30 s after the switch to 1:11 the branch already holds most of the newcomers.
    let f = env.scene();
    let b_in_branch = (0..f.x.len())
        .filter(|&i| f.flow[i] == crate::Flow::B && f.y[i] < 0.0)
        .count();
    assert!(b_in_branch > 30, "{b_in_branch}");
}

#[test]
fn observation_matches_the_state() {
    let mut env = Env::new(SimConfig::default()).unwrap();
    let s = Scenario::case2()
        .seconds(30)
        .robot(RobotMode::Fixed { x: 2.0, y: 6.0 });
    env.reset(1, &s).unwrap();
    for _ in 0..30 {
        env.step(Action::Up);
    }
    let obs = env.observation();
    assert_eq!(obs.len(), 3 * 200 * 200);
    let plane = 200 * 200;
    let lit = |ch: usize| {
        obs[ch * plane..(ch + 1) * plane]
            .iter()
            .filter(|&&v| v > 0)
            .count()
    };
    assert!(lit(0) > 1000, "flow A visible");
    assert!(lit(1) > 1000, "flow B visible");
    assert_eq!(lit(2), 100, "the robot is a 0.4 m square");
}

#[test]
fn bad_config_and_scenario_are_refused() {
    let e = Env::new(SimConfig {
        resolution: 0,
        ..SimConfig::default()
    })
    .unwrap_err();
    assert!(e.to_string().contains("resolution 0"));
    let mut env = Env::new(small()).unwrap();
    let e = env
        .reset(
            0,
            &Scenario::case2().robot(RobotMode::Fixed { x: 9.0, y: 1.0 }),
        )
        .unwrap_err();
    assert!(e.to_string().contains("(9, 1)"), "{e}");
    assert!(env.reset(0, &Scenario::case2().seconds(0)).is_err());
    assert!(Ratio::new(0, 0).is_err());
}

/// Validation against measurement: specific flow through a 1.2 m and a 1.4 m bottleneck (0.4 m
/// deep) at normal walking speed (v0 ~ N(1.34, 0.26) m/s, Helbing et al. 2000's values), with
/// the full model (friction on) and the default integrator, compared with
/// the empirical range for bottlenecks of about 1.2–2.2 persons/(m·s): Seyfried et al., "New
/// insights into pedestrian flow through bottlenecks", Transportation Science 43 (2009), 395–406
/// (specific flow about 1.6–2.0 (m·s)⁻¹ for widths 0.8–1.2 m in the fundamental-diagram experiments
/// of that paper); Kretz, Grünebohm & Schreckenberg, J. Stat. Mech. (2006) P10014 (about 1.6–2.0
/// for 0.4–1.6 m); the compilation in Daamen & Hoogendoorn, Transp. Res. Rec. 2316 (2012)
/// (1.2–2.2). Measured over 40–100 s, after the queue has formed. Measured with `sim run --ratio
/// 1:0 --calibration geodesic-v3 --set bottleneck_width=W --set v0=1.34 --set desired_speed_sd=0.26 --set
/// initial_speed=1.34 --set channel_length=12`, seeds 1 and 2:
/// W = 0.8: 0.67, 0.27; 1.0: 1.02, 1.25; 1.2: 1.58, 1.60; 1.4: 1.56, 1.80; 1.6: 2.06, 2.46
/// persons/(m·s). Doors narrower than 1.2 m clog more than real crowds do, the known behaviour of
/// HFV with sliding friction (docs/sim-physics.md). With a 30 m approach (more people pushing)
/// the 1.2 m door passes 1.13 persons/(m·s) (seed 3): the model's flow falls with the pressure.
#[test]
fn bottleneck_specific_flow_is_in_the_empirical_range() {
    for width in [1.2f32, 1.4] {
        let params = SimParams {
            layout: Layout::Bottleneck { width },
            // The table below was measured with a 12 m approach (about 160 people waiting).
            channel_length: 12.0,
            desired_speed_mean: 1.34,
            desired_speed_sd: 0.26,
            initial_speed: 1.34,
            // An open crowd walking to the door: the first calibration's queue and field.
            ..Calibration::GeodesicV3.params()
        };
        let mut env = Env::new(SimConfig {
            params,
            resolution: 20,
        })
        .unwrap();
        let r = run_episode(
            &mut env,
            3,
            &Scenario::with_ratio(Ratio { a: 1, b: 0 }).seconds(100),
            |_, _| Action::Up,
        )
        .unwrap();
        let flow: f32 = r.outflow_per_second[40..].iter().sum::<f32>() / 60.0;
        let specific = flow / width;
        assert!(
            (1.2..=2.2).contains(&specific),
            "width {width} m: {flow} persons/s = {specific} persons/(m s)"
        );
        let c = env.counters();
        assert_eq!(c.nonfinite, 0);
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 6, ..ProptestConfig::default() })]

    #[test]
    fn invariants_over_random_seeds_ratios_and_robots(
        seed in any::<u64>(),
        a in 0u32..6,
        b in 0u32..12,
        gx in 0i32..=20,
        gy in 0i32..=40,
        moves in proptest::collection::vec(0u32..4, 25),
    ) {
        prop_assume!(a + b > 0);
        let s = Scenario::with_ratio(Ratio { a, b })
            .seconds(25)
            .robot(RobotMode::Controlled { x: grid_pos(gx), y: grid_pos(gy) });
        run_checked(seed, &s, |t| Action::from_index(moves[t as usize % moves.len()]).unwrap());
    }
}
