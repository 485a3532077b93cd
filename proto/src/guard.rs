//! The checks every pnp server makes at the door, in one place: the bearer token (when the
//! server has one) and the protocol version of the request.

use tonic::{Request, Status};

use crate::PROTOCOL_VERSION;

/// UNAUTHENTICATED unless the request carries `authorization: Bearer <token>` (no token
/// configured: everything passes).
pub fn check_auth<T>(token: &Option<String>, req: &Request<T>) -> Result<(), Status> {
    let Some(token) = token else { return Ok(()) };
    let got = req.metadata().get("authorization").and_then(|v| v.to_str().ok());
    if got.and_then(|v| v.strip_prefix("Bearer ")) == Some(token.as_str()) {
        Ok(())
    } else {
        Err(Status::unauthenticated("missing or wrong token (metadata `authorization: Bearer <token>`)"))
    }
}

/// FAILED_PRECONDITION naming both versions unless `found` is this build's.
pub fn check_protocol(found: u32) -> Result<(), Status> {
    if found == PROTOCOL_VERSION {
        Ok(())
    } else {
        Err(Status::failed_precondition(format!("protocol version {found}, this server speaks {PROTOCOL_VERSION}")))
    }
}
