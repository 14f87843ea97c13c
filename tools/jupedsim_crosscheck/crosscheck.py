#!/usr/bin/env python3
"""Cross-check of pedreg's merge scene in a second simulator, JuPedSim.

The scene (metres) is the one of `sim/src/geometry.rs` and `sim/src/world.rs`:

* walkable area = main channel x in [-L, 9], y in [4, 8] (flow A from the west) UNION branch
  channel x in [0, 4], y in [-L, 4] (flow B from the south); the exit corridor is x in [4, 8];
  it runs on to x = 9 so that pedestrians can cross the exit line x = 8, where an exit stage
  (polygon x in [8, 9], y in [4, 8]) is the target; everyone whose centre is past x = 8 is
  removed (marked for removal whatever its stage) and counted as an exit;
* flow A: straight to the exit stage; flow B, `--b-route headings`: a waypoint stage at
  (2, 4.5), and once level with y = 4.5 (or at x >= 4) it is switched to the exit (pedreg's
  Headings turn_y 4.5); `--b-route corner`: straight to the exit, JuPedSim's shortest path past
  the inner corner (4, 4);
* the robot is a fixed 0.4 m x 0.4 m square hole in the walkable polygon;
* spawning as in `World::spawn`/`World::place`: demand `--demand` per second (credit capped at
  4), at most `--cap` pedestrians present, the flow due by the inflow ratio (A is due while its
  share is not ahead of the ratio), each newcomer placed without overlap in its spawn box, else
  in the channel behind it, `--spawn-tries` random points per region; when neither has room the
  spawn waits (a queue forms in the channel);
* desired speed ~ N(v0, sd) clipped at +-3 sd, radius ~ U(0.25, 0.35);
* measurement: exits per second; reward = mean of the last 5 per-second counts (fewer at the
  start, as `Env::step`), accumulated over the episode.

pedreg's closed-v2 calibration (`--population closed --cap 300 --channel-length 6 --v0 2.0
--b-route direct`, see `run_episode_v2`): the first `--cap` enter as the queue; then every exit
re-enters in its flow's spawn box at the freest of `--reentry-tries` random points that
JuPedSim's model constraint (and `--reentry-min-gap`) accepts, or waits for the next step;
`--b-route direct` steers both flows along pedreg's fixed headings (A east; B north until
`--b-turn-y`, then east) through a direct-steering stage.

Run `crosscheck.py --help` for the options; README.md has the commands that produced
`results/`.
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import statistics
import sys
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import box

import jupedsim as jps

EXIT_X = 8.0
CORRIDOR_END_X = 9.0
SPAWN_A = (-5.0, 4.5, -3.0, 7.5)
SPAWN_B = (0.5, -5.0, 3.5, -3.0)
ROBOT_HALF = 0.2
WARMUP_S = 20  # zero-exit runs are counted from here on


# --------------------------------------------------------------------------------------------
# Command line


def parse_ratio(s: str) -> tuple[int, int]:
    a, b = s.split(":")
    a, b = int(a), int(b)
    if a < 0 or b < 0 or a + b == 0:
        raise argparse.ArgumentTypeError(f"bad ratio {s!r}")
    return a, b


def parse_robot(s: str) -> tuple[float, float] | None:
    if s.strip().lower() == "none":
        return None
    x, y = (float(v) for v in s.split(","))
    if not (0.0 <= x <= 4.0 and 0.0 <= y <= 8.0):
        raise argparse.ArgumentTypeError(f"robot {s!r} outside x in [0,4], y in [0,8]")
    return x, y


def robot_name(r: tuple[float, float] | None) -> str:
    return "none" if r is None else f"{r[0]:g},{r[1]:g}"


def ratio_name(r: tuple[int, int]) -> str:
    return f"{r[0]}:{r[1]}"


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ratio", type=parse_ratio, action="append",
                   help="inflow ratio A:B (repeatable; default 2:1)")
    p.add_argument("--robot", type=parse_robot, action="append",
                   help="robot centre x,y or 'none' (repeatable; default none)")
    p.add_argument("--seeds", default="1", help="comma-separated seeds (default 1)")
    p.add_argument("--seconds", type=int, default=400, help="episode length, s (default 400)")
    p.add_argument("--model", choices=["cfsm", "cfsm2", "sfm"], default="cfsm",
                   help="cfsm = CollisionFreeSpeedModel, cfsm2 = CollisionFreeSpeedModelV2, "
                        "sfm = SocialForceModel (friction set by --sfm-friction, default 0)")
    p.add_argument("--b-route", choices=["headings", "corner", "direct"], default="headings",
                   help="flow B: headings = waypoint at --b-waypoint then the exit; "
                        "corner = straight to the exit (shortest path past the corner (4,4)); "
                        "direct = pedreg's fixed headings for BOTH flows by direct steering "
                        "(A east; B north until --b-turn-y or x >= 4, then east): every "
                        "--steer-every steps each agent's target is set --steer-lookahead m "
                        "ahead along its heading")
    p.add_argument("--steer-lookahead", type=float, default=0.5,
                   help="direct: distance of the steering target ahead of the agent, m")
    p.add_argument("--steer-every", type=int, default=1,
                   help="direct: targets are reset every this many steps (default 1)")
    p.add_argument("--population", choices=["open", "closed"], default="open",
                   help="open = the queue at --demand per second up to --cap present (the old "
                        "behaviour); closed = pedreg's closed-v2 Recirculate: the first --cap "
                        "enter as the queue, then every exit re-enters at once in its flow's "
                        "spawn box (the flow due by the ratio) at the freest of --reentry-tries "
                        "random points that JuPedSim's model constraint accepts, else it waits "
                        "for the next step (a deferred re-entry)")
    p.add_argument("--reentry-tries", type=int, default=32,
                   help="closed: random points per re-entry attempt (pedreg: 4 * spawn_tries)")
    p.add_argument("--reentry-min-gap", type=float, default=-math.inf,
                   help="closed: a re-entry point is acceptable only if its clearance (gap to "
                        "the nearest body, m; negative = overlap) is at least this, on top of "
                        "JuPedSim's model constraint (default: the model constraint only; 0 = "
                        "no overlap)")
    p.add_argument("--outside", choices=["fail", "remove"], default="fail",
                   help="v2 episodes (closed or direct): an agent whose centre left the walkable "
                        "polygon makes JuPedSim's router throw at the next step (fail: the "
                        "episode ends there); remove: it is removed, counted as 'escaped', not "
                        "as an exit, and (closed) re-enters like an exit")
    p.add_argument("--b-waypoint", default="2.0,4.5", help="flow B's waypoint x,y (headings)")
    p.add_argument("--b-waypoint-distance", type=float, default=0.5,
                   help="distance at which the waypoint counts as reached, m (default 0.5)")
    p.add_argument("--b-turn-y", type=float, default=4.5,
                   help="headings: a flow-B agent still heading for the waypoint switches to the "
                        "exit once its y >= this or its x >= 4 (pedreg's Headings turn_y 4.5)")
    p.add_argument("--length", "--channel-length", dest="length", type=float, default=12.0,
                   help="channel length L, m (default 12)")
    p.add_argument("--cap", type=int, default=300, help="most pedestrians present (default 300)")
    p.add_argument("--demand", type=float, default=40.0,
                   help="pedestrians per second trying to enter (default 40, as pedreg)")
    p.add_argument("--spawn-tries", type=int, default=8)
    p.add_argument("--v0", type=float, default=3.0, help="mean desired speed, m/s")
    p.add_argument("--v0-sd", type=float, default=0.2)
    p.add_argument("--radius-min", type=float, default=0.25)
    p.add_argument("--radius-max", type=float, default=0.35)
    p.add_argument("--initial-speed", type=float, default=2.0,
                   help="entry speed, m/s (SFM only; CFSM is first order and has no velocity "
                        "state)")
    p.add_argument("--dt", type=float, default=0.01, help="JuPedSim step, s (its default 0.01)")
    p.add_argument("--window", type=int, default=5, help="reward window, s (default 5)")
    # Model parameters (JuPedSim defaults unless stated).
    p.add_argument("--cfsm-time-gap", type=float, default=1.0)
    p.add_argument("--cfsm-strength-neighbor", type=float, default=8.0)
    p.add_argument("--cfsm-range-neighbor", type=float, default=0.1)
    p.add_argument("--cfsm-strength-geometry", type=float, default=5.0)
    p.add_argument("--cfsm-range-geometry", type=float, default=0.02)
    p.add_argument("--sfm-friction", type=float, default=0.0,
                   help="SFM sliding friction kappa (JuPedSim's default 240000; here 0)")
    p.add_argument("--sfm-body-force", type=float, default=120000.0,
                   help="SFM body force k (JuPedSim's default 120000)")
    p.add_argument("--stuck-window", type=int, default=60,
                   help="an agent is 'stuck' at the end when it moved < 0.1 m in this many s")
    p.add_argument("--snapshot-at", type=float, action="append", default=[],
                   help="write DIR/snapshots/<episode>-t<T>.png of the positions at T s")
    p.add_argument("--out", required=True, help="output directory")
    a = p.parse_args(argv)
    a.ratio = a.ratio or [(2, 1)]
    a.robot = a.robot or [None]
    a.seeds = [int(s) for s in a.seeds.split(",") if s.strip()]
    a.b_waypoint = tuple(float(v) for v in a.b_waypoint.split(","))
    return a


# --------------------------------------------------------------------------------------------
# Scene


def walkable_area(length: float, robot: tuple[float, float] | None):
    area = shapely.union(box(-length, 4.0, CORRIDOR_END_X, 8.0), box(0.0, -length, 4.0, 4.0))
    if robot is not None:
        x, y = robot
        area = area.difference(box(x - ROBOT_HALF, y - ROBOT_HALF, x + ROBOT_HALF, y + ROBOT_HALF))
    return shapely.normalize(area)


def build_model(a):
    if a.model == "cfsm":
        return jps.CollisionFreeSpeedModel(
            strength_neighbor_repulsion=a.cfsm_strength_neighbor,
            range_neighbor_repulsion=a.cfsm_range_neighbor,
            strength_geometry_repulsion=a.cfsm_strength_geometry,
            range_geometry_repulsion=a.cfsm_range_geometry,
        )
    if a.model == "cfsm2":
        return jps.CollisionFreeSpeedModelV2()
    return jps.SocialForceModel(body_force=a.sfm_body_force, friction=a.sfm_friction)


def agent_parameters(a, pos, radius, v0, journey, stage, heading):
    if a.model == "cfsm":
        return jps.CollisionFreeSpeedModelAgentParameters(
            position=pos, time_gap=a.cfsm_time_gap, desired_speed=v0, radius=radius,
            journey_id=journey, stage_id=stage)
    if a.model == "cfsm2":
        return jps.CollisionFreeSpeedModelV2AgentParameters(
            position=pos, time_gap=a.cfsm_time_gap, desired_speed=v0, radius=radius,
            journey_id=journey, stage_id=stage,
            strength_neighbor_repulsion=a.cfsm_strength_neighbor,
            range_neighbor_repulsion=a.cfsm_range_neighbor,
            strength_geometry_repulsion=a.cfsm_strength_geometry,
            range_geometry_repulsion=a.cfsm_range_geometry)
    # HFV 2000 parameters, as pedreg's: m 80, tau 0.5, A 2000, B 0.08.
    return jps.SocialForceModelAgentParameters(
        position=pos, orientation=heading, journey_id=journey, stage_id=stage,
        velocity=(a.initial_speed * heading[0], a.initial_speed * heading[1]),
        mass=80.0, desired_speed=v0, reaction_time=0.5, agent_scale=2000.0,
        obstacle_scale=2000.0, force_distance=0.08, radius=radius)


# --------------------------------------------------------------------------------------------
# One episode


@dataclass
class Episode:
    ratio: tuple[int, int]
    robot: tuple[float, float] | None
    seed: int


class Messages:
    """Counts what JuPedSim reports through its warning and error callbacks."""

    def __init__(self):
        self.warnings = 0
        self.errors = 0
        self.last = ""

    def warning(self, msg):
        self.warnings += 1
        self.last = msg

    def error(self, msg):
        self.errors += 1
        self.last = msg


MESSAGES = Messages()
jps.set_warning_callback(MESSAGES.warning)
jps.set_error_callback(MESSAGES.error)


class SecondProbes:
    """Once a second, for both episode loops: the reward (mean exits over the window), the
    accumulated outflow, the per-second CSV row, the snapshots, and the stability probes (agents
    with a non-finite position or outside the walkable area, the longest run without an exit after
    the warm-up, and those stuck at the end)."""

    def __init__(self, a, ep: Episode, area, per_second_writer, snapshot_dir):
        self.a, self.ep, self.area = a, ep, area
        self.area_tol = area.buffer(1e-6)
        self.per_second_writer, self.snapshot_dir = per_second_writer, snapshot_dir
        self.window: deque[int] = deque(maxlen=a.window)
        self.accumulated = 0.0
        self.raw = 0
        self.nan_agent_seconds = 0
        self.outside_agent_seconds = 0
        self.zero_run = 0
        self.zero_run_max = 0
        self.snapshots: deque[dict[int, tuple[float, float]]] = deque(maxlen=a.stuck_window + 1)
        self.snap_times = sorted(a.snapshot_at)

    def second(self, sim, t, exits, spawned, radius, pending):
        self.window.append(exits)
        reward = sum(self.window) / len(self.window)
        self.accumulated += reward
        self.raw += exits
        pos = {ag.id: ag.position for ag in sim.agents()}
        if pos:
            xy = np.array(list(pos.values()), dtype=float)
            finite = np.isfinite(xy).all(axis=1)
            self.nan_agent_seconds += int((~finite).sum())
            inside = shapely.contains_xy(self.area_tol, xy[finite, 0], xy[finite, 1])
            self.outside_agent_seconds += int((~inside).sum())
        self.snapshots.append(pos)
        if t > WARMUP_S:
            self.zero_run = self.zero_run + 1 if exits == 0 else 0
            self.zero_run_max = max(self.zero_run_max, self.zero_run)
        a, ep = self.a, self.ep
        self.per_second_writer.writerow([
            a.model, a.b_route, ratio_name(ep.ratio), robot_name(ep.robot), ep.seed, t, exits,
            len(pos), spawned[0], spawned[1], f"{reward:.3f}", f"{self.accumulated:.3f}", pending])
        while self.snap_times and self.snap_times[0] <= t:
            write_snapshot(self.snapshot_dir, a, ep, self.snap_times.pop(0), self.area, pos, radius)

    def stuck(self) -> int:
        """Present at the end and moved < 0.1 m over the last `stuck_window` seconds."""
        if len(self.snapshots) < self.snapshots.maxlen:
            return 0
        old, new = self.snapshots[0], self.snapshots[-1]
        return sum(1 for aid, (x, y) in new.items()
                   if aid in old and math.hypot(x - old[aid][0], y - old[aid][1]) < 0.1)

    def agents_end(self) -> int:
        return len(self.snapshots[-1]) if self.snapshots else 0

    def row(self, t, wall, agents_max, warnings, errors, exception, population, counts):
        """The episode's results row: the run, its outflow and size, the loop's own `counts`
        (in their order), then the stability probes."""
        a, ep = self.a, self.ep
        row = {"model": a.model, "b_route": a.b_route}
        if population is not None:
            row["population"] = population
        row |= {
            "ratio": ratio_name(ep.ratio), "robot": robot_name(ep.robot), "seed": ep.seed,
            "seconds": t, "accumulated_outflow": round(self.accumulated, 3), "raw_exits": self.raw,
            "wall_seconds": round(wall, 1), "agents_max": agents_max,
            "agents_end": self.agents_end(),
        }
        row |= counts
        row |= {
            "stuck_end": self.stuck(), "zero_exit_run_max_s": self.zero_run_max,
            "nan_agent_seconds": self.nan_agent_seconds,
            "outside_agent_seconds": self.outside_agent_seconds,
            "jps_warnings": warnings, "jps_errors": errors, "exception": exception,
        }
        return row


def entry_regions(flow: int, length: float, radius_max: float):
    """Where a newcomer of `flow` may be placed: its spawn box, then the channel behind it."""
    bx0, by0, bx1, by1 = SPAWN_A if flow == 0 else SPAWN_B
    if flow == 0:
        behind = (-length + radius_max, by0, bx0, by1)
    else:
        behind = (bx0, -length + radius_max, bx1, by0)
    regions = [(bx0, by0, bx1, by1)]
    if behind[0] < behind[2] and behind[1] < behind[3]:
        regions.append(behind)
    return regions


def turn_level_agents(sim, heading_wp, turned_zone, journey, stage) -> int:
    """Flow-B agents still heading for the waypoint that are now level with it go on to the exit
    (`journey`, `stage`); returns how many did."""
    turned = 0
    for zone in turned_zone if heading_wp else []:
        for aid in sim.agents_in_polygon(zone):
            if aid in heading_wp:
                sim.switch_agent_journey(aid, journey, stage)
                heading_wp.discard(aid)
                turned += 1
    return turned


def exit_journeys(sim, a):
    """The exit stage and both flows' journeys: flow A straight to the exit, flow B (headings) via
    its waypoint, else straight too. Returns (exit_stage, journey_a, journey_b, first_b,
    turned_zone), where turned_zone holds the convex pieces in which a flow-B agent counts as
    level with the waypoint (agents_in_polygon takes convex polygons only), or None."""
    exit_stage = sim.add_exit_stage(box(EXIT_X, 4.0, CORRIDOR_END_X, 8.0))
    journey_a = sim.add_journey(jps.JourneyDescription([exit_stage]))
    if a.b_route != "headings":
        journey_b = sim.add_journey(jps.JourneyDescription([exit_stage]))
        return exit_stage, journey_a, journey_b, exit_stage, None
    wp = sim.add_waypoint_stage(a.b_waypoint, a.b_waypoint_distance)
    jd = jps.JourneyDescription([wp, exit_stage])
    jd.set_transition_for_stage(wp, jps.Transition.create_fixed_transition(exit_stage))
    turned_zone = [box(0.0, a.b_turn_y, CORRIDOR_END_X, 8.0),
                   box(4.0, 4.0, CORRIDOR_END_X, a.b_turn_y)]
    return exit_stage, journey_a, sim.add_journey(jd), wp, turned_zone


def run_episode(a, ep: Episode, per_second_writer, snapshot_dir):
    rng = np.random.default_rng(ep.seed)
    length = a.length
    area = walkable_area(length, ep.robot)
    probes = SecondProbes(a, ep, area, per_second_writer, snapshot_dir)
    sim = jps.Simulation(model=build_model(a), geometry=area, dt=a.dt)
    exit_stage, journey_a, journey_b, first_b, turned_zone = exit_journeys(sim, a)
    exit_zone = box(EXIT_X, 4.0, CORRIDOR_END_X, 8.0)
    heading_wp: set[int] = set()  # flow-B agents still heading for the waypoint
    b_turned = 0

    warn0, err0 = MESSAGES.warnings, MESSAGES.errors
    radius: dict[int, float] = {}
    spawned = [0, 0]
    credit = 0.0
    spawn_waits = 0
    add_rejects = 0
    steps_per_s = round(1.0 / a.dt)
    agents_max = 0
    exception = ""
    a_num, b_num = ep.ratio
    t0 = time.perf_counter()

    def next_flow() -> int:
        if a_num == 0 or (b_num > 0 and spawned[0] * b_num > spawned[1] * a_num):
            return 1
        return 0

    def free(px, py, r) -> bool:
        for j in sim.agents_in_range((px, py), r + a.radius_max):
            qx, qy = sim.agent(j).position
            s = radius[j] + r
            if (qx - px) ** 2 + (qy - py) ** 2 < s * s:
                return False
        return True

    def place(flow: int) -> bool:
        nonlocal add_rejects
        r = float(rng.uniform(a.radius_min, a.radius_max))
        for x0, y0, x1, y1 in entry_regions(flow, length, a.radius_max):
            for _ in range(a.spawn_tries):
                px = float(rng.uniform(x0, x1))
                py = float(rng.uniform(y0, y1))
                if not free(px, py, r):
                    continue
                z = float(np.clip(rng.standard_normal(), -3.0, 3.0))
                v0 = max(0.1, a.v0 + a.v0_sd * z)
                heading = (1.0, 0.0) if flow == 0 else (0.0, 1.0)
                journey, stage = (journey_a, exit_stage) if flow == 0 else (journey_b, first_b)
                try:
                    aid = sim.add_agent(
                        agent_parameters(a, (px, py), r, v0, journey, stage, heading))
                except RuntimeError:
                    add_rejects += 1
                    continue
                radius[aid] = r
                if flow == 1 and turned_zone is not None:
                    heading_wp.add(aid)
                return True
        return False

    for t in range(1, a.seconds + 1):
        exits = 0
        try:
            for _ in range(steps_per_s):
                credit = min(credit + a.demand * a.dt, 4.0)
                while credit >= 1.0 and sim.agent_count() < a.cap:
                    flow = next_flow()
                    if not place(flow):
                        spawn_waits += 1
                        break
                    credit -= 1.0
                    spawned[flow] += 1
                # The exit line x = 8 removes everyone who crossed it, whatever its stage (a
                # flow-B agent pushed past its waypoint would otherwise turn back).
                for aid in sim.agents_in_polygon(exit_zone):
                    sim.mark_agent_for_removal(aid)
                b_turned += turn_level_agents(sim, heading_wp, turned_zone, journey_a, exit_stage)
                sim.iterate()
                removed = sim.removed_agents()
                exits += len(removed)
                for aid in removed:
                    radius.pop(aid, None)
                    heading_wp.discard(aid)
                agents_max = max(agents_max, sim.agent_count())
        except Exception as e:  # noqa: BLE001 - any failure of the engine ends the episode
            exception = f"{type(e).__name__}: {e}".replace("\n", " ")[:200]
        probes.second(sim, t, exits, spawned, radius, 0)
        if exception:
            break
    wall = time.perf_counter() - t0
    return probes.row(t, wall, agents_max, MESSAGES.warnings - warn0, MESSAGES.errors - err0,
                      exception, population=None, counts={
            "spawned_a": spawned[0],
            "spawned_b": spawned[1],
            "spawn_waits": spawn_waits,
            "add_rejects": add_rejects,
            "b_turned_by_rule": b_turned,
    })


def run_episode_v2(a, ep: Episode, per_second_writer, snapshot_dir):
    """An episode with `--population closed` and/or `--b-route direct` (pedreg's closed-v2).

    Unlike `run_episode`, every agent's position is read from JuPedSim after every step, so the
    overlap tests of spawning use exact positions, the agents added in the same step included
    (JuPedSim's own `agents_in_range` and its add-time model check use the neighbour grid of the
    last step, which lacks them). The exit line marks agents whose centre is at x >= 8 after a
    step; they are removed at the start of the next step and no longer count as present when the
    re-entries of that step are placed (pedreg removes and re-enters in the same substep).
    """
    rng = np.random.default_rng(ep.seed)
    length = a.length
    area = walkable_area(length, ep.robot)
    probes = SecondProbes(a, ep, area, per_second_writer, snapshot_dir)
    sim = jps.Simulation(model=build_model(a), geometry=area, dt=a.dt)
    closed = a.population == "closed"
    direct = a.b_route == "direct"
    turned_zone = None
    if direct:
        steer_stage = sim.add_direct_steering_stage()
        journey_steer = sim.add_journey(jps.JourneyDescription([steer_stage]))
        journey_a = journey_b = journey_steer
        stage_a = first_b = steer_stage
    else:
        exit_stage, journey_a, journey_b, first_b, turned_zone = exit_journeys(sim, a)
        stage_a = exit_stage
    heading_wp: set[int] = set()
    b_turned = 0

    # The steering target: `lookahead` m ahead along pedreg's fixed heading (world.rs `heading`,
    # Navigation::Headings): A east (north if below y = 4), B north while y < turn_y and x < 4,
    # then east. Targets are kept inside the walkable polygon (JuPedSim's router throws on a
    # target outside it) and out of the robot's square.
    turn_y = a.b_turn_y
    look = a.steer_lookahead
    x_max = CORRIDOR_END_X - 0.01
    if ep.robot is not None:
        m = ROBOT_HALF + 0.02
        hole = (ep.robot[0] - m, ep.robot[1] - m, ep.robot[0] + m, ep.robot[1] + m)
    else:
        hole = None
    steer_fallbacks = 0

    def target_for(x, y, flow):
        nonlocal steer_fallbacks
        north = (y < 4.0) if flow == 0 else (y < turn_y and x < 4.0)
        d = look
        for _ in range(4):
            if north:
                tx, ty = min(max(x, 0.01), 3.99), y + d
            else:
                tx, ty = min(x + d, x_max), min(max(y, 4.01), 7.99)
            if hole is None or not (hole[0] < tx < hole[2] and hole[1] < ty < hole[3]):
                return tx, ty
            d *= 0.5
        # Still in the robot's square: step away from its centre instead.
        steer_fallbacks += 1
        ux, uy = x - ep.robot[0], y - ep.robot[1]
        n = math.hypot(ux, uy) or 1.0
        return x + 0.05 * ux / n, y + 0.05 * uy / n

    warn0, err0 = MESSAGES.warnings, MESSAGES.errors
    radius: dict[int, float] = {}
    flow_of: dict[int, int] = {}
    spawned = [0, 0]
    entered = 0
    credit = 0.0
    spawn_waits = 0
    add_rejects = 0
    # Closed population: re-entries due but not placed in their first spawn phase.
    pending = 0
    reentries = 0
    reentry_deferred = 0
    reentry_failed_steps = 0
    pending_steps = 0
    pending_max = 0
    marked: set[int] = set()
    stage_exits = 0
    escaped = 0
    remove_outside = a.outside == "remove"
    hole_exact = None if ep.robot is None else (
        ep.robot[0] - ROBOT_HALF, ep.robot[1] - ROBOT_HALF,
        ep.robot[0] + ROBOT_HALF, ep.robot[1] + ROBOT_HALF)

    def inside_area(x, y) -> bool:
        if not ((-length < x < CORRIDOR_END_X and 4.0 < y < 8.0)
                or (0.0 < x < 4.0 and -length < y <= 4.0)):
            return False
        return hole_exact is None or not (hole_exact[0] <= x <= hole_exact[2]
                                          and hole_exact[1] <= y <= hole_exact[3])
    # Present agents (not marked), exact positions after the last step, plus this step's adds.
    cur_x = np.zeros(0)
    cur_y = np.zeros(0)
    cur_r = np.zeros(0)
    steps_per_s = round(1.0 / a.dt)
    agents_max = 0
    exception = ""
    a_num, b_num = ep.ratio
    model_min_dist = a.model == "sfm"  # SFM's add check: centre distance > own radius
    t0 = time.perf_counter()

    def next_flow() -> int:
        if a_num == 0 or (b_num > 0 and spawned[0] * b_num > spawned[1] * a_num):
            return 1
        return 0

    def add(flow: int, px: float, py: float, r: float) -> bool:
        nonlocal add_rejects, cur_x, cur_y, cur_r
        z = float(np.clip(rng.standard_normal(), -3.0, 3.0))
        v0 = max(0.1, a.v0 + a.v0_sd * z)
        heading = (1.0, 0.0) if flow == 0 else (0.0, 1.0)
        journey, stage = (journey_a, stage_a) if flow == 0 else (journey_b, first_b)
        try:
            aid = sim.add_agent(agent_parameters(a, (px, py), r, v0, journey, stage, heading))
        except RuntimeError:
            add_rejects += 1
            return False
        radius[aid] = r
        flow_of[aid] = flow
        if direct:
            sim.agent(aid).target = target_for(px, py, flow)
        if flow == 1 and turned_zone is not None:
            heading_wp.add(aid)
        cur_x = np.append(cur_x, px)
        cur_y = np.append(cur_y, py)
        cur_r = np.append(cur_r, r)
        return True

    def place(flow: int) -> bool:
        """The queue: no overlap, in the spawn box, else in the channel behind it."""
        r = float(rng.uniform(a.radius_min, a.radius_max))
        for x0, y0, x1, y1 in entry_regions(flow, length, a.radius_max):
            for _ in range(a.spawn_tries):
                px = float(rng.uniform(x0, x1))
                py = float(rng.uniform(y0, y1))
                s = cur_r + r
                if np.any((cur_x - px) ** 2 + (cur_y - py) ** 2 < s * s):
                    continue
                if add(flow, px, py, r):
                    return True
        return False

    def place_anyway(flow: int) -> bool:
        """A re-entry: the freest of `reentry_tries` points in the box that JuPedSim accepts."""
        r = float(rng.uniform(a.radius_min, a.radius_max))
        x0, y0, x1, y1 = SPAWN_A if flow == 0 else SPAWN_B
        px = rng.uniform(x0, x1, a.reentry_tries)
        py = rng.uniform(y0, y1, a.reentry_tries)
        if len(cur_x):
            d = np.hypot(px[:, None] - cur_x[None, :], py[:, None] - cur_y[None, :])
            gap = (d - cur_r[None, :] - r).min(axis=1)
            dmin = d.min(axis=1)
        else:
            gap = np.full(a.reentry_tries, np.inf)
            dmin = gap
        for i in np.argsort(-gap, kind="stable"):
            # JuPedSim's model constraint (CollisionFreeSpeedModel: no overlap; SocialForceModel:
            # every other centre farther than the newcomer's radius), applied here with exact
            # positions since JuPedSim checks against the last step's grid only.
            ok = dmin[i] > r if model_min_dist else gap[i] > 0.0
            if not ok or gap[i] < a.reentry_min_gap:
                continue
            if add(flow, float(px[i]), float(py[i]), r):
                return True
        return False

    steer_now = True
    for t in range(1, a.seconds + 1):
        exits = 0
        try:
            for k in range(steps_per_s):
                present = sim.agent_count() - len(marked)
                if closed and entered >= a.cap:
                    placed = 0
                    before = pending
                    new_due = (a.cap - present) - before
                    while present < a.cap:
                        flow = next_flow()
                        if not place_anyway(flow):
                            reentry_failed_steps += 1
                            break
                        spawned[flow] += 1
                        entered += 1
                        present += 1
                        placed += 1
                    reentries += placed
                    # FIFO: the older pending re-entries are served first.
                    reentry_deferred += max(0, new_due - max(0, placed - before))
                    pending = a.cap - present
                    pending_steps += pending
                    pending_max = max(pending_max, pending)
                else:
                    credit = min(credit + a.demand * a.dt, 4.0)
                    while credit >= 1.0 and present < a.cap:
                        flow = next_flow()
                        if not place(flow):
                            spawn_waits += 1
                            break
                        credit -= 1.0
                        spawned[flow] += 1
                        entered += 1
                        present += 1
                b_turned += turn_level_agents(sim, heading_wp, turned_zone, journey_a, stage_a)
                sim.iterate()
                # The agents marked after the last step are gone now; JuPedSim does not list
                # them in removed_agents() (they were counted when marked). What it lists are
                # agents an exit stage removed (none expected: they are marked first).
                for aid in marked:
                    radius.pop(aid, None)
                    flow_of.pop(aid, None)
                    heading_wp.discard(aid)
                marked.clear()
                removed = sim.removed_agents()
                exits += len(removed)
                stage_exits += len(removed)
                for aid in removed:
                    radius.pop(aid, None)
                    flow_of.pop(aid, None)
                    heading_wp.discard(aid)
                agents_max = max(agents_max, sim.agent_count())
                # Exact positions; the exit line; the steering targets.
                steer_now = direct and (k % a.steer_every == 0)
                xs, ys, rs = [], [], []
                for ag in sim.agents():
                    x, y = ag.position
                    if remove_outside and not inside_area(x, y):
                        aid = ag.id
                        sim.mark_agent_for_removal(aid)
                        marked.add(aid)
                        escaped += 1
                        continue
                    if x >= EXIT_X:
                        aid = ag.id
                        sim.mark_agent_for_removal(aid)
                        marked.add(aid)
                        exits += 1
                        continue
                    if steer_now:
                        ag.target = target_for(x, y, flow_of[ag.id])
                    xs.append(x)
                    ys.append(y)
                    rs.append(radius[ag.id])
                cur_x = np.array(xs)
                cur_y = np.array(ys)
                cur_r = np.array(rs)
        except Exception as e:  # noqa: BLE001 - any failure of the engine ends the episode
            exception = f"{type(e).__name__}: {e}".replace("\n", " ")[:200]
        probes.second(sim, t, exits, spawned, radius, pending)
        if exception:
            break
    wall = time.perf_counter() - t0
    return probes.row(t, wall, agents_max, MESSAGES.warnings - warn0, MESSAGES.errors - err0,
                      exception, population=a.population, counts={
            "spawned_a": spawned[0],
            "spawned_b": spawned[1],
            "spawn_waits": spawn_waits,
            "add_rejects": add_rejects,
            "reentries": reentries,
            "reentry_deferred": reentry_deferred,
            "reentry_failed_steps": reentry_failed_steps,
            "reentry_pending_agent_s": round(pending_steps * a.dt, 2),
            "reentry_pending_max": pending_max,
            "steer_fallbacks": steer_fallbacks,
            "stage_exits": stage_exits,
            "escaped": escaped,
            "b_turned_by_rule": b_turned,
    })


def write_snapshot(snapshot_dir, a, ep, t, area, pos, radius):
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.patches import Circle
    except ImportError:
        return
    os.makedirs(snapshot_dir, exist_ok=True)
    fig, ax = plt.subplots(figsize=(8, 8))
    ext = area.exterior.xy
    ax.plot(*ext, "k-", lw=1)
    for hole in area.interiors:
        ax.fill(*hole.xy, color="k")
    for aid, (x, y) in pos.items():
        ax.add_patch(Circle((x, y), radius.get(aid, 0.3), fill=False, lw=0.6))
    ax.axvline(EXIT_X, color="g", lw=0.8)
    ax.set_aspect("equal")
    ax.set_title(f"{a.model} {a.b_route} {ratio_name(ep.ratio)} robot {robot_name(ep.robot)} "
                 f"seed {ep.seed} t={t:g}s n={len(pos)}")
    name = f"{a.model}-{a.b_route}-{ratio_name(ep.ratio).replace(':', 'to')}-" \
           f"{robot_name(ep.robot).replace(',', '_')}-s{ep.seed}-t{t:g}.png"
    fig.savefig(os.path.join(snapshot_dir, name), dpi=80)
    plt.close(fig)


# --------------------------------------------------------------------------------------------
# Summary


def summarise(rows, path, a):
    closed = bool(rows) and "reentry_deferred" in rows[0]
    lines = [
        f"# JuPedSim cross-check: {a.model}, flow B route {a.b_route}",
        "",
        f"JuPedSim {jps.__version__} ({jps.__commit__}); L = {a.length:g} m, {a.seconds} s, "
        f"dt {a.dt:g} s, cap {a.cap}, demand {a.demand:g}/s, v0 ~ N({a.v0:g}, {a.v0_sd:g}), "
        f"r ~ U({a.radius_min:g}, {a.radius_max:g}); population {a.population}"
        + (f" (re-entry at the freest accepted of {a.reentry_tries} points, else deferred)"
           if a.population == "closed" else "")
        + (f"; direct steering, look-ahead {a.steer_lookahead:g} m every {a.steer_every} "
           "step(s)" if a.b_route == "direct" else "") + ".",
        "",
        "Accumulated outflow = sum over seconds of the mean of the last "
        f"{a.window} per-second exit counts. Gain = mean vs the same ratio's 'none'; paired = "
        "mean +- sd over seeds of the per-seed gain.",
        "",
        "| ratio | robot | n | accumulated outflow mean | sd | raw exits mean | gain vs none | "
        "paired gain | stuck_end | max zero-exit run s | exceptions |"
        + (" deferred re-entries | pending max |" if closed else ""),
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"
        + (" --- | --- |" if closed else ""),
    ]
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        groups.setdefault((r["ratio"], r["robot"]), []).append(r)
    ratios = list(dict.fromkeys(r["ratio"] for r in rows))
    robots = list(dict.fromkeys(r["robot"] for r in rows))
    for ratio in ratios:
        base = groups.get((ratio, "none"))
        base_mean = statistics.mean(x["accumulated_outflow"] for x in base) if base else None
        base_by_seed = {x["seed"]: x["accumulated_outflow"] for x in base} if base else {}
        for robot in robots:
            g = groups.get((ratio, robot))
            if not g:
                continue
            acc = [x["accumulated_outflow"] for x in g]
            m = statistics.mean(acc)
            sd = statistics.stdev(acc) if len(acc) > 1 else float("nan")
            rawm = statistics.mean(x["raw_exits"] for x in g)
            if base_mean and robot != "none":
                gain = f"{100.0 * (m / base_mean - 1.0):+.1f}%"
                paired = [100.0 * (x["accumulated_outflow"] / base_by_seed[x["seed"]] - 1.0)
                          for x in g if base_by_seed.get(x["seed"])]
                if len(paired) > 1:
                    pg = f"{statistics.mean(paired):+.1f}% +- {statistics.stdev(paired):.1f}"
                elif paired:
                    pg = f"{paired[0]:+.1f}%"
                else:
                    pg = "-"
            else:
                gain, pg = "-", "-"
            stuck = "/".join(str(x["stuck_end"]) for x in g)
            zr = "/".join(str(x["zero_exit_run_max_s"]) for x in g)
            exc = sum(1 for x in g if x["exception"])
            extra = ""
            if closed:
                extra = (" " + "/".join(str(x["reentry_deferred"]) for x in g) + " | "
                         + "/".join(str(x["reentry_pending_max"]) for x in g) + " |")
            lines.append(f"| {ratio} | {robot} | {len(g)} | {m:.1f} | {sd:.1f} | {rawm:.1f} | "
                         f"{gain} | {pg} | {stuck} | {zr} | {exc} |{extra}")
    walls = [x["wall_seconds"] for x in rows]
    lines += ["", f"Wall time per episode: mean {statistics.mean(walls):.1f} s, "
              f"max {max(walls):.1f} s ({len(rows)} episodes)."]
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


def main(argv=None):
    a = parse_args(argv)
    os.makedirs(a.out, exist_ok=True)
    results_path = os.path.join(a.out, "results.csv")
    per_second_path = os.path.join(a.out, "outflow_per_second.csv")
    rows = []
    with open(per_second_path, "w", newline="") as fps:
        ps = csv.writer(fps)
        ps.writerow(["model", "b_route", "ratio", "robot", "seed", "t", "exits", "agents",
                     "spawned_a", "spawned_b", "reward", "accumulated",
                     "pending_reentries"])
        for ratio in a.ratio:
            for robot in a.robot:
                for seed in a.seeds:
                    ep = Episode(ratio, robot, seed)
                    run = run_episode_v2 if (a.population == "closed" or
                                             a.b_route == "direct") else run_episode
                    row = run(a, ep, ps, os.path.join(a.out, "snapshots"))
                    rows.append(row)
                    fps.flush()
                    print(" ".join(f"{k}={v}" for k, v in row.items()), flush=True)
                    with open(results_path, "w", newline="") as fr:
                        w = csv.DictWriter(fr, fieldnames=list(rows[0].keys()))
                        w.writeheader()
                        w.writerows(rows)
    summarise(rows, os.path.join(a.out, "summary.md"), a)
    print(open(os.path.join(a.out, "summary.md")).read())
    return 0


if __name__ == "__main__":
    sys.exit(main())
