//! Raw bytes → prost decode of `fibvla.v1.Observation` (what tonic's codec
//! and the Zenoh transport do) → `transport::proto::observation` → the
//! engine's validation and preprocessing in a fresh session.
#![no_main]

use fibvla::transport::proto;
use fibvla_proto::v1 as pb;
use libfuzzer_sys::fuzz_target;
use prost::Message;

fuzz_target!(init: fibvla_fuzz::let_codec_panics_reach_their_containment(), |data: &[u8]| {
    let Ok(msg) = pb::Observation::decode(data) else {
        return;
    };
    // The gRPC service's size check reads this; it must not overflow.
    std::hint::black_box(msg.encoded_len());
    let Ok(obs) = proto::observation(msg) else {
        return;
    };
    fibvla_fuzz::ingest(obs);
});
