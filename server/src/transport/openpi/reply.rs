//! The frames the server sends: the metadata map right after the upgrade
//! and one action map per observation, msgpack-encoded the way openpi's
//! `WebsocketPolicyServer` encodes them (str keys; actions as a bin-keyed
//! msgpack-numpy array; timings as float64).

use super::mapping::KeyMap;
use super::numpy::f32_array;
use crate::engine::{Chunk, PolicyInfo};
use crate::temporal::SparseMapping;
use rmpv::Value as Out;

fn s(v: &str) -> Out {
    Out::from(v)
}

fn uints(v: &[u32]) -> Out {
    Out::Array(v.iter().map(|&x| Out::from(x)).collect())
}

/// Encodes a value; writing to a `Vec` cannot fail.
pub fn encode(v: &Out) -> Vec<u8> {
    let mut out = Vec::new();
    // io::Write for Vec never errors, so neither does the encoder.
    let _ = rmpv::encode::write_value(&mut out, v);
    out
}

/// The metadata frame (`WebsocketClientPolicy.get_server_metadata()`).
pub fn metadata(
    session_id: &str,
    info: &PolicyInfo,
    map: &KeyMap,
    history: &SparseMapping,
) -> Vec<u8> {
    let steps_per_request = history.steps_per_request;
    let cameras = Out::Map(map.cameras.iter().map(|(k, c)| (s(k), s(c))).collect());
    let entries = vec![
        ("server", s("fibvla")),
        ("version", s(&info.version)),
        ("model", s(&info.model)),
        ("session_id", s(session_id)),
        (
            "cameras",
            Out::Array(info.cameras.iter().map(|c| s(c)).collect()),
        ),
        ("image_width", Out::from(info.image_width)),
        ("image_height", Out::from(info.image_height)),
        ("state_dim", Out::from(info.state_dim)),
        ("action_dim", Out::from(info.action_dim)),
        ("action_horizon", Out::from(info.chunk_length)),
        ("execute_steps", Out::from(steps_per_request)),
        ("steps_per_request", Out::from(steps_per_request)),
        ("offsets", uints(&info.offsets)),
        ("sampling_scheme", s(&info.sampling_scheme)),
        ("fusion", s(&info.fusion)),
        ("state_history", Out::Boolean(info.state_history)),
        (
            "history",
            Out::Map(vec![
                (s("steps_per_request"), Out::from(steps_per_request)),
                (s("offsets"), uints(&history.offsets)),
                (s("resolved_offsets"), uints(&history.effective)),
                (s("exact"), Out::from(history.exact as u64)),
                (
                    s("distinct_frames"),
                    Out::from(history.distinct_frames as u64),
                ),
                (s("complete"), Out::Boolean(history.is_complete())),
            ]),
        ),
        (
            "openpi",
            Out::Map(vec![
                (s("preset"), s(&map.preset)),
                (s("cameras"), cameras),
                (s("state"), s(&map.state)),
                (s("prompt"), s(&map.prompt)),
            ]),
        ),
    ];
    encode(&Out::Map(
        entries.into_iter().map(|(k, v)| (s(k), v)).collect(),
    ))
}

/// Milliseconds the transport measured for one request.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ServerTiming {
    /// The engine call, as openpi's server times `policy.infer`.
    pub infer_ms: f64,
    /// The previous request's round trip on this connection (frame
    /// received → reply sent); absent on the first reply, as in openpi.
    pub prev_total_ms: Option<f64>,
}

/// One action reply; `policy_ms` is the engine's own time for the request.
pub fn actions(
    values: &[f32],
    horizon: usize,
    dim: usize,
    policy_ms: f64,
    t: ServerTiming,
) -> Vec<u8> {
    let mut server = vec![(s("infer_ms"), Out::F64(t.infer_ms))];
    if let Some(prev) = t.prev_total_ms {
        server.push((s("prev_total_ms"), Out::F64(prev)));
    }
    encode(&Out::Map(vec![
        (s("actions"), f32_array(values, &[horizon, dim])),
        (
            s("policy_timing"),
            Out::Map(vec![(s("infer_ms"), Out::F64(policy_ms))]),
        ),
        (s("server_timing"), Out::Map(server)),
    ]))
}

/// The reply for an engine chunk.
pub fn chunk(c: &Chunk, t: ServerTiming) -> Vec<u8> {
    actions(
        &c.actions,
        c.horizon as usize,
        c.action_dim as usize,
        c.timing.total_ms,
        t,
    )
}

#[cfg(test)]
mod tests {
    use super::super::msgpack::{decode, Value};
    use super::super::numpy::ndarray;
    use super::*;

    fn hex(s: &str) -> Vec<u8> {
        (0..s.len())
            .step_by(2)
            .map(|i| u8::from_str_radix(&s[i..i + 2], 16).expect("hex"))
            .collect()
    }

    /// A reply recorded from openpi's own `WebsocketPolicyServer` (dummy
    /// policy): ours, for the same actions and timings, matches it byte for
    /// byte.
    #[test]
    fn reply_matches_recorded_openpi_bytes() {
        let recorded = hex(concat!(
            "83a7616374696f6e7384c40b5f5f6e6461727261795f5fc3c40464617461c4100000003f000080bf0000803e00000040c4056474797065a33c6634c405736861",
            "7065920202ad706f6c6963795f74696d696e6781a8696e6665725f6d73cb3ff8000000000000ad7365727665725f74696d696e6781a8696e6665725f6d73cb3f",
            "c92b90a77e0000",
        ));
        assert_eq!(recorded.len(), 135);
        let server_ms = f64::from_be_bytes(recorded[127..135].try_into().unwrap());
        let ours = actions(
            &[0.5, -1.0, 0.25, 2.0],
            2,
            2,
            1.5,
            ServerTiming {
                infer_ms: server_ms,
                prev_total_ms: None,
            },
        );
        assert_eq!(ours, recorded);
    }

    #[test]
    fn later_replies_carry_prev_total_ms() {
        let b = actions(
            &[1.0; 6],
            3,
            2,
            2.0,
            ServerTiming {
                infer_ms: 3.0,
                prev_total_ms: Some(4.5),
            },
        );
        let v = decode(&b).unwrap();
        let a = ndarray(v.get("actions").unwrap()).unwrap().unwrap();
        assert_eq!(a.shape, vec![3, 2]);
        assert_eq!(a.dtype_name, "<f4");
        let st = v.get("server_timing").unwrap();
        assert_eq!(st.get("prev_total_ms"), Some(&Value::F64(4.5)));
        assert_eq!(st.get("infer_ms"), Some(&Value::F64(3.0)));
    }

    /// The recorded metadata frame, to pin the encoder's integer and float
    /// forms to what Python's msgpack writes.
    #[test]
    fn encoder_matches_python_msgpack_forms() {
        let v = Out::Map(vec![(
            s("reset_pose"),
            Out::Array(vec![
                Out::from(0),
                Out::F64(-1.5),
                Out::F64(1.5),
                Out::from(0),
                Out::from(0),
                Out::from(0),
            ]),
        )]);
        let want = hex("81aa72657365745f706f736596" /* map, key, array(6) */);
        let mut want = want;
        want.extend(hex("00cbbff8000000000000cb3ff8000000000000000000"));
        assert_eq!(encode(&v), want);
    }

    #[test]
    fn metadata_has_the_documented_keys() {
        let info = crate::engine::PolicyInfo {
            model: "m".into(),
            version: "1".into(),
            cameras: vec!["image".into()],
            image_width: 32,
            image_height: 32,
            state_dim: 8,
            action_dim: 7,
            chunk_length: 50,
            execute_steps: 3,
            offsets: vec![1, 2],
            sampling_scheme: "fib".into(),
            fusion: "cte".into(),
            state_history: false,
            reused_from_previous: 0,
            new_frames_per_request: 1,
            max_batch: 1,
        };
        let map = KeyMap {
            preset: "libero".into(),
            cameras: vec![("observation/image".into(), "image".into())],
            state: "observation/state".into(),
            prompt: "prompt".into(),
        };
        let b = metadata(
            "openpi-1",
            &info,
            &map,
            &SparseMapping::new(&info.offsets, 5),
        );
        let v = decode(&b).unwrap();
        for k in [
            "session_id",
            "cameras",
            "state_dim",
            "action_dim",
            "action_horizon",
            "execute_steps",
            "offsets",
            "sampling_scheme",
            "fusion",
            "model",
            "server",
            "version",
            "openpi",
        ] {
            assert!(v.get(k).is_some(), "{k}");
        }
        assert_eq!(v.get("execute_steps"), Some(&Value::Int(5)));
        assert_eq!(v.get("action_horizon"), Some(&Value::Int(50)));
        assert_eq!(
            v.get("openpi")
                .and_then(|o| o.get("cameras"))
                .and_then(|c| c.get("observation/image")),
            Some(&Value::Str("image"))
        );
        // Offsets 1 and 2 both resolve to the previous request's frame.
        let history = v.get("history").expect("history");
        assert_eq!(
            history.get("resolved_offsets"),
            Some(&Value::Array(vec![Value::Int(5), Value::Int(5)]))
        );
        assert_eq!(history.get("exact"), Some(&Value::Int(0)));
        assert_eq!(history.get("distinct_frames"), Some(&Value::Int(1)));
        assert_eq!(history.get("complete"), Some(&Value::Bool(false)));
    }
}
