//! The navigation rules: each pedestrian's desired direction.

use super::Flow;
use crate::Navigation;
use crate::geometry::Geometry;

/// The desired direction of a pedestrian of `flow` at (x, y) under the navigation rule.
#[inline(always)]
pub(super) fn heading(nav: Navigation, geom: &Geometry, x: f32, y: f32, flow: Flow) -> (f32, f32) {
    // The corridor starts at x = 4; below y = 4 is the branch channel.
    match (nav, flow) {
        (Navigation::Geodesic, _) | (Navigation::Waypoint { .. }, Flow::A) => geom.direction(x, y),
        (Navigation::Headings { .. }, Flow::A) => {
            if y < 4.0 {
                (0.0, 1.0)
            } else {
                (1.0, 0.0)
            }
        }
        (Navigation::Headings { turn_y }, Flow::B) => {
            if y < turn_y && x < 4.0 {
                (0.0, 1.0)
            } else {
                (1.0, 0.0)
            }
        }
        (Navigation::Target { x: tx, y: ty }, _) => {
            let (dx, dy) = (tx - x, ty - y);
            let d = (dx * dx + dy * dy).sqrt();
            if x < tx && d > 1e-3 {
                (dx / d, dy / d)
            } else {
                (1.0, 0.0)
            }
        }
        (Navigation::Waypoint { x: wx, y: wy }, Flow::B) => {
            let (dx, dy) = (wx - x, wy - y);
            let d = (dx * dx + dy * dy).sqrt();
            if y < wy && x < 4.0 && d > 1e-3 {
                (dx / d, dy / d)
            } else {
                geom.direction(x, y)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::SimParams;

    #[test]
    fn headings_send_flow_b_up_its_channel_and_the_field_cuts_the_corner() {
        let g = Geometry::new(&SimParams::default());
        let b_at = |nav, x, y| heading(nav, &g, x, y, Flow::B);
        let headings = Navigation::Headings { turn_y: 4.5 };
        // Below the turn, flow B walks straight up; above it, east; flow A always east.
        assert_eq!(b_at(headings, 1.0, 3.0), (0.0, 1.0));
        assert_eq!(b_at(headings, 1.0, 4.6), (1.0, 0.0));
        assert_eq!(heading(headings, &g, -2.0, 5.0, Flow::A), (1.0, 0.0));
        // The geodesic field turns flow B toward the inner corner (4, 4) before it gets there.
        let (ex, ey) = b_at(Navigation::Geodesic, 1.0, 3.0);
        assert!(ex > 0.5 && ey > 0.0, "({ex}, {ey})");
        // The waypoint rule aims at the waypoint until level with it, then follows the field.
        let wp = Navigation::Waypoint { x: 2.0, y: 6.0 };
        let (ex, ey) = b_at(wp, 1.0, 3.0);
        assert!((ex - 1.0 / 10f32.sqrt()).abs() < 1e-5 && (ey - 3.0 / 10f32.sqrt()).abs() < 1e-5);
        assert_eq!(b_at(wp, 1.0, 6.5), g.direction(1.0, 6.5));
        // The target rule: both flows aim at the point, then walk east past it.
        let target = Navigation::Target { x: 4.0, y: 6.0 };
        let (ex, ey) = heading(target, &g, 1.0, 2.0, Flow::B);
        assert!(
            (ex - 0.6).abs() < 1e-5 && (ey - 0.8).abs() < 1e-5,
            "({ex}, {ey})"
        );
        assert_eq!(heading(target, &g, 5.0, 7.0, Flow::A), (1.0, 0.0));
    }
}
