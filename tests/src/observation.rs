//! The synthetic observations the tests send: JPEG images at 64x48, the
//! client crate's moving pattern and state.

use fibvla_client::synthetic::{observation, Encoding};
use fibvla_proto::v1 as pb;

/// Step `step` of an episode for `session` with these cameras and state
/// size.
pub fn jpeg_obs(session: &str, step: u64, cameras: &[String], state_dim: usize) -> pb::Observation {
    observation(session, step, cameras, state_dim, (64, 48), Encoding::Jpeg)
}

/// Step `step` for an opened session, shaped as its info asks.
pub fn obs_for(s: &fibvla_client::Session, step: u64) -> pb::Observation {
    jpeg_obs(&s.id, step, &s.info.cameras, s.info.state_dim as usize)
}

/// Step `step` for the tiny checkpoint (`CkptSpec::tiny`), where no
/// session info is at hand (a Zenoh key names the session).
pub fn tiny_obs(session: &str, step: u64) -> pb::Observation {
    let cameras = ["image".to_string(), "wrist_image".to_string()];
    jpeg_obs(session, step, &cameras, 8)
}
