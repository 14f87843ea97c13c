//! Telling a resent item from a new one. An actor's sink stamps its stream with a session id and,
//! after a broken stream, resends what may have been lost; per (actor, environment), an item at or
//! before the newest one its session delivered is a resend. A new session (a restarted sender)
//! counts from nothing. The store applies it to transitions and episode reports, and the learner
//! to the reports it reads from an external replay.

use std::collections::HashMap;

/// The newest items each (actor, environment) delivered in its current session.
#[derive(Debug, Clone, Default)]
pub struct Resends {
    latest: HashMap<(u32, u32), Latest>,
}

#[derive(Debug, Clone, Copy)]
struct Latest {
    session: u64,
    /// (episode, step) of the newest transition.
    transition: Option<(u64, u32)>,
    /// Episode of the newest report.
    report: Option<u64>,
}

impl Resends {
    /// Whether transition `(episode, step)` of `env` was delivered before in `session`.
    pub fn is_resent_transition(&mut self, session: u64, env: (u32, u32), key: (u64, u32)) -> bool {
        self.latest_of(session, env)
            .transition
            .is_some_and(|last| key <= last)
    }

    /// Records transition `(episode, step)` of `env` as stored: its session's newest.
    pub fn stored_transition(&mut self, session: u64, env: (u32, u32), key: (u64, u32)) {
        self.latest_of(session, env).transition = Some(key);
    }

    /// Records the report of `episode` of `env` and answers true, or answers false when `session`
    /// delivered it (or a later one) before.
    pub fn new_report(&mut self, session: u64, env: (u32, u32), episode: u64) -> bool {
        let latest = self.latest_of(session, env);
        if latest.report.is_some_and(|last| episode <= last) {
            return false;
        }
        latest.report = Some(episode);
        true
    }

    /// How many environments are tracked.
    pub fn environments(&self) -> usize {
        self.latest.len()
    }

    /// Forgets every environment: each one's next item counts as new.
    pub fn clear(&mut self) {
        self.latest.clear();
    }

    fn latest_of(&mut self, session: u64, env: (u32, u32)) -> &mut Latest {
        let fresh = Latest {
            session,
            transition: None,
            report: None,
        };
        let latest = self.latest.entry(env).or_insert(fresh);
        if latest.session != session {
            *latest = fresh;
        }
        latest
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_item_resent_in_its_session_is_recognised() {
        let mut r = Resends::default();
        let env = (1, 0);
        assert!(!r.is_resent_transition(7, env, (0, 0)));
        r.stored_transition(7, env, (0, 3));
        assert!(r.is_resent_transition(7, env, (0, 3)));
        assert!(
            r.is_resent_transition(7, env, (0, 1)),
            "older than the newest"
        );
        assert!(!r.is_resent_transition(7, env, (0, 4)));
        assert!(
            !r.is_resent_transition(7, (1, 1), (0, 0)),
            "another environment"
        );
        assert!(r.new_report(7, env, 0));
        assert!(!r.new_report(7, env, 0));
        assert!(r.new_report(7, env, 1));
        // A restarted sender: a new session counts from nothing, transitions and reports alike.
        assert!(!r.is_resent_transition(8, env, (0, 0)));
        assert!(r.new_report(8, env, 0));
        assert_eq!(r.environments(), 2);
        r.clear();
        assert_eq!(r.environments(), 0);
        assert!(r.new_report(8, env, 0));
    }
}
