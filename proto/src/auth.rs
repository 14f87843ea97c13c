//! Bearer-token authorisation shared by every pedreg server.
//!
//! Two tokens: the actor token may write (insert transitions, sample) and read; the robot token
//! may only read (weights, planner, status). Handlers call [`Tokens::authorize`] first thing.

use tonic::{Request, Status};

/// What an RPC needs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// Weights, planner, status: actor or robot token.
    Read,
    /// Insert, sample, priority updates: actor token only.
    Write,
}

/// The configured tokens. `disabled()` turns checks off, for explicit loopback development only.
#[derive(Clone, PartialEq, Eq)]
pub struct Tokens {
    actor: Option<String>,
    robot: Option<String>,
    enabled: bool,
}

impl std::fmt::Debug for Tokens {
    // Never print a secret.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Tokens")
            .field("actor", &self.actor.as_ref().map(|_| "<set>"))
            .field("robot", &self.robot.as_ref().map(|_| "<set>"))
            .field("enabled", &self.enabled)
            .finish()
    }
}

impl Tokens {
    /// Checks on. A token must be non-empty, printable ASCII without spaces (it travels in a header).
    pub fn new(actor: impl Into<String>, robot: impl Into<String>) -> Result<Self, String> {
        let (actor, robot) = (actor.into(), robot.into());
        for (name, token) in [("actor", &actor), ("robot", &robot)] {
            if token.is_empty() || !token.bytes().all(|b| b.is_ascii_graphic()) {
                return Err(format!(
                    "the {name} token must be non-empty printable ASCII without spaces"
                ));
            }
        }
        if actor == robot {
            return Err("the actor and robot tokens must differ, or robots could write".into());
        }
        Ok(Self {
            actor: Some(actor),
            robot: Some(robot),
            enabled: true,
        })
    }

    /// Checks off: every request is allowed. Only for loopback development, by explicit choice.
    pub fn disabled() -> Self {
        Self {
            actor: None,
            robot: None,
            enabled: false,
        }
    }

    pub fn enabled(&self) -> bool {
        self.enabled
    }

    /// UNAUTHENTICATED without a valid token; PERMISSION_DENIED for a robot token on a write.
    pub fn authorize<T>(&self, request: &Request<T>, access: Access) -> Result<(), Status> {
        if !self.enabled {
            return Ok(());
        }
        let header = request.metadata().get("authorization").ok_or_else(|| {
            Status::unauthenticated(
                "missing `authorization: Bearer <token>` metadata; pass --token with the actor or robot token",
            )
        })?;
        let presented = header
            .to_str()
            .ok()
            .and_then(|v| v.strip_prefix("Bearer "))
            .ok_or_else(|| {
                Status::unauthenticated("`authorization` metadata must be `Bearer <token>`")
            })?;
        let is = |token: &Option<String>| {
            token
                .as_deref()
                .is_some_and(|t| constant_time_eq(t.as_bytes(), presented.as_bytes()))
        };
        match (is(&self.actor), is(&self.robot), access) {
            (true, _, _) => Ok(()),
            (false, true, Access::Read) => Ok(()),
            (false, true, Access::Write) => Err(Status::permission_denied(
                "the robot token is read-only; this RPC needs the actor token",
            )),
            (false, false, _) => Err(Status::unauthenticated("invalid token")),
        }
    }
}

/// Adds `authorization: Bearer <token>` to a client request.
pub fn with_token<T>(mut request: Request<T>, token: Option<&str>) -> Result<Request<T>, Status> {
    if let Some(token) = token {
        let value = format!("Bearer {token}")
            .parse()
            .map_err(|_| Status::invalid_argument("token is not valid header text"))?;
        request.metadata_mut().insert("authorization", value);
    }
    Ok(request)
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[cfg(test)]
mod tests {
    use super::*;
    use tonic::Code;

    fn request(token: Option<&str>) -> Request<()> {
        with_token(Request::new(()), token).unwrap()
    }

    #[test]
    fn tokens_grant_what_they_should() {
        let tokens = Tokens::new("actor-secret", "robot-secret").unwrap();
        assert!(
            tokens
                .authorize(&request(Some("actor-secret")), Access::Write)
                .is_ok()
        );
        assert!(
            tokens
                .authorize(&request(Some("actor-secret")), Access::Read)
                .is_ok()
        );
        assert!(
            tokens
                .authorize(&request(Some("robot-secret")), Access::Read)
                .is_ok()
        );
        let denied = tokens
            .authorize(&request(Some("robot-secret")), Access::Write)
            .unwrap_err();
        assert_eq!(denied.code(), Code::PermissionDenied);
        for bad in [None, Some("nope"), Some("actor-secre")] {
            let err = tokens.authorize(&request(bad), Access::Read).unwrap_err();
            assert_eq!(err.code(), Code::Unauthenticated, "{bad:?}");
        }
        let mut raw = Request::new(());
        raw.metadata_mut()
            .insert("authorization", "actor-secret".parse().unwrap());
        assert_eq!(
            tokens.authorize(&raw, Access::Read).unwrap_err().code(),
            Code::Unauthenticated
        );
    }

    #[test]
    fn disabled_allows_everything_and_bad_tokens_are_refused() {
        assert!(
            Tokens::disabled()
                .authorize(&request(None), Access::Write)
                .is_ok()
        );
        assert!(Tokens::new("", "r").is_err());
        assert!(Tokens::new("a b", "r").is_err());
        assert!(Tokens::new("same", "same").is_err());
        assert!(!format!("{:?}", Tokens::new("s3cret", "other").unwrap()).contains("s3cret"));
    }
}
