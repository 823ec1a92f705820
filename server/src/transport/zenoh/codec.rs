//! Payloads: protobuf messages of `fibvla.v1`, labelled
//! `application/protobuf;<message name>`.

use super::super::proto;
use super::error::RequestError;
use crate::engine;
use fibvla_proto::v1 as pb;
use prost::Message;
use zenoh::bytes::{Encoding, ZBytes};

/// The encoding of a reply or publication carrying `message` (e.g.
/// `fibvla.v1.ActionChunk`).
pub fn encoding(message: &'static str) -> Encoding {
    Encoding::APPLICATION_PROTOBUF.with_schema(message)
}

pub fn encode(m: &impl Message) -> Vec<u8> {
    m.encode_to_vec()
}

/// Encodings we accept for a protobuf payload. Unlabelled payloads
/// (Zenoh's default `zenoh/bytes`) are accepted: most clients never set one.
fn accepted(encoding: &Encoding) -> Result<(), RequestError> {
    let label = encoding.to_string();
    let mime = label.split(';').next().unwrap_or_default();
    match mime {
        ""
        | "zenoh/bytes"
        | "application/protobuf"
        | "application/x-protobuf"
        | "application/octet-stream" => Ok(()),
        other => Err(RequestError::Payload(format!(
            "encoding {other:?}: send a protobuf message, encoding application/protobuf"
        ))),
    }
}

/// Decodes a `what` message (e.g. "fibvla.v1.Observation"); an absent
/// payload decodes as the empty message.
pub fn decode<M: Message + Default>(
    payload: Option<&ZBytes>,
    encoding: Option<&Encoding>,
    what: &str,
) -> Result<M, RequestError> {
    let Some(payload) = payload else {
        return Ok(M::default());
    };
    if let Some(e) = encoding {
        accepted(e)?;
    }
    M::decode(payload.to_bytes().as_ref())
        .map_err(|e| RequestError::Payload(format!("not a protobuf {what}: {e}")))
}

/// An observation sent for `session` (on its `/obs` or `/infer` key). Its
/// own `session_id` may be empty; the key's session is authoritative. On
/// failure, also the step (when the message could be read).
pub fn observation(
    session: &str,
    payload: Option<&ZBytes>,
    encoding: Option<&Encoding>,
) -> Result<engine::Observation, (RequestError, u64)> {
    let mut o: pb::Observation =
        decode(payload, encoding, "fibvla.v1.Observation").map_err(|e| (e, 0))?;
    let step = o.step;
    if o.session_id.is_empty() {
        o.session_id = session.to_string();
    } else if o.session_id != session {
        let e = RequestError::SessionMismatch {
            key: session.to_string(),
            body: o.session_id,
        };
        return Err((e, step));
    }
    proto::observation(o).map_err(|e| (e.into(), step))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decodes_and_refuses() {
        let obs = pb::Observation {
            session_id: "s".into(),
            step: 7,
            ..Default::default()
        };
        let bytes = ZBytes::from(encode(&obs));
        let enc = encoding("fibvla.v1.Observation");
        let back: pb::Observation = decode(Some(&bytes), Some(&enc), "o").unwrap();
        assert_eq!(back, obs);
        let back: pb::Observation =
            decode(Some(&bytes), Some(&Encoding::ZENOH_BYTES), "o").unwrap();
        assert_eq!(back.step, 7);
        let e = decode::<pb::Observation>(Some(&bytes), Some(&Encoding::APPLICATION_JSON), "o");
        assert!(e.unwrap_err().to_string().contains("application/json"));
        let junk = ZBytes::from(vec![0xff, 0xff, 0xff]);
        let e = decode::<pb::Observation>(Some(&junk), None, "fibvla.v1.Observation");
        assert!(e.unwrap_err().to_string().contains("not a protobuf"));
        let empty: pb::OpenSessionRequest = decode(None, None, "o").unwrap();
        assert_eq!(empty, pb::OpenSessionRequest::default());
        let o = observation("s", Some(&bytes), None).unwrap();
        assert_eq!((o.session_id.as_str(), o.step), ("s", 7));
        let (e, step) = observation("t", Some(&bytes), None).unwrap_err();
        assert_eq!(step, 7);
        assert!(e.to_string().contains("\"t\""), "{e}");
    }
}
