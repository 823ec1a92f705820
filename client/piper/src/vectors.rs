//! Replays `testdata/sdk_vectors.json` — produced by piper_sdk 0.6.2 itself
//! (client/scripts/piper/make_vectors.py) — through our codec. Nothing here
//! is an expectation we computed: the bytes and decoded values are the SDK's.

use serde_json::Value;

use super::feedback::Feedback;
use super::frame::CanFrame;
use super::{kinematics, sdk};

const VECTORS: &str = include_str!("testdata/sdk_vectors.json");

fn doc() -> Value {
    serde_json::from_str(VECTORS).expect("sdk_vectors.json is valid JSON")
}

fn frame(id: &Value, data: &Value) -> CanFrame {
    let text = format!(
        "{}#{}",
        id.as_str().expect("id"),
        data.as_str().expect("data")
    );
    text.parse().expect("vector frame")
}

/// `MotionCtrl_2` → `motion-ctrl-2`, `JointMitCtrl` → `joint-mit-ctrl`.
fn kebab(sdk_name: &str) -> String {
    let mut out = String::new();
    for (i, c) in sdk_name.chars().enumerate() {
        if c == '_' {
            out.push('-');
        } else if c.is_ascii_uppercase() {
            if i > 0 && !out.ends_with('-') {
                out.push('-');
            }
            out.push(c.to_ascii_lowercase());
        } else {
            out.push(c);
        }
    }
    out
}

fn arg_text(v: &Value) -> String {
    match v {
        Value::Number(n) => n.to_string(),
        other => panic!("unexpected argument {other}"),
    }
}

#[test]
fn kebab_names() {
    assert_eq!(kebab("MotionCtrl_2"), "motion-ctrl-2");
    assert_eq!(
        kebab("SearchMotorMaxAngleSpdAccLimit"),
        "search-motor-max-angle-spd-acc-limit"
    );
    assert_eq!(kebab("MoveCAxisUpdateCtrl"), "move-c-axis-update-ctrl");
}

#[test]
fn every_sdk_tx_vector_encodes_byte_for_byte() {
    let doc = doc();
    let tx = doc["tx"].as_array().expect("tx array");
    assert!(tx.len() >= 40, "too few TX vectors: {}", tx.len());
    let mut checked = 0;
    for v in tx {
        let call = v["call"].as_str().expect("call");
        let args: Vec<String> = v["args"]
            .as_array()
            .expect("args")
            .iter()
            .map(arg_text)
            .collect();
        let ours = sdk::frames(&kebab(call), &args);
        match (&v["error"], &v["frames"]) {
            (Value::String(sdk_err), _) => {
                assert!(
                    ours.is_err(),
                    "{call}{args:?}: the SDK refused ({sdk_err}) but we encoded {ours:?}"
                );
            }
            (_, Value::Array(frames)) => {
                let want: Vec<CanFrame> =
                    frames.iter().map(|f| frame(&f["id"], &f["data"])).collect();
                let got = ours.unwrap_or_else(|e| panic!("{call}{args:?}: {e}"));
                assert_eq!(got, want, "{call}{args:?}");
            }
            _ => panic!("malformed vector {v}"),
        }
        checked += 1;
    }
    assert_eq!(checked, tx.len());
}

/// Every field the SDK reported must be in our JSON with the same value.
/// One documented difference: piper_sdk replaces enum values it has no name
/// for with 0xFF ("UNKNOWN"); we keep the raw byte, so for those only the
/// `*_name` is compared.
fn assert_fields_match(ctx: &str, sdk: &Value, ours: &Value) {
    let (Value::Object(sdk), Value::Object(ours_m)) = (sdk, ours) else {
        panic!("{ctx}: expected objects, SDK {sdk} ours {ours}");
    };
    for (k, want) in sdk {
        if sdk.get(&format!("{k}_name")).and_then(Value::as_str) == Some("UNKNOWN") {
            continue;
        }
        let got = ours_m
            .get(k)
            .unwrap_or_else(|| panic!("{ctx}: field {k} missing from {ours}"));
        match (want, got) {
            (Value::Number(a), Value::Number(b)) => {
                let (a, b) = (a.as_f64().expect("num"), b.as_f64().expect("num"));
                assert!(
                    (a - b).abs() <= 1e-9 * a.abs().max(1.0),
                    "{ctx}: {k} SDK {a} ours {b}"
                );
            }
            (Value::Object(_), _) => assert_fields_match(&format!("{ctx}.{k}"), want, got),
            _ => assert_eq!(want, got, "{ctx}: {k}"),
        }
    }
}

#[test]
fn every_sdk_rx_vector_decodes_to_the_sdk_values() {
    let doc = doc();
    let rx = doc["rx"].as_array().expect("rx array");
    assert!(rx.len() >= 30, "too few RX vectors");
    for v in rx {
        let f = frame(&v["id"], &v["data"]);
        let fb = Feedback::decode(&f).unwrap_or_else(|e| panic!("{f}: {e}"));
        assert_fields_match(&f.to_string(), &v["sdk"], &fb.to_json());
        // And back: the simulator's encoder gives a frame that decodes the
        // same (reserved bytes, such as 0x2A8 B7, go out as 0).
        assert_eq!(Feedback::decode(&fb.encode()), Ok(fb), "re-encoding {f}");
    }
}

#[test]
fn enable_status_is_bit_6_of_the_low_speed_status() {
    let doc = doc();
    let e = &doc["enable_status"];
    let want: Vec<bool> = e["sdk_enable_status"]
        .as_array()
        .expect("list")
        .iter()
        .map(|b| b.as_bool().expect("bool"))
        .collect();
    let got: Vec<bool> = e["frames"]
        .as_array()
        .expect("frames")
        .iter()
        .map(|f| match Feedback::decode(&frame(&f["id"], &f["data"])) {
            Ok(Feedback::LowSpeed(l)) => l.enabled(),
            other => panic!("{other:?}"),
        })
        .collect();
    assert_eq!(got, want);
}

#[test]
fn forward_kinematics_matches_the_sdk() {
    let doc = doc();
    for v in doc["fk"].as_array().expect("fk") {
        let j: Vec<f64> = v["joints_rad"]
            .as_array()
            .expect("j")
            .iter()
            .map(|x| x.as_f64().expect("f"))
            .collect();
        let want: Vec<f64> = v["pose"]
            .as_array()
            .expect("p")
            .iter()
            .map(|x| x.as_f64().expect("f"))
            .collect();
        let got = kinematics::forward(&[j[0], j[1], j[2], j[3], j[4], j[5]]);
        for (a, b) in want.iter().zip(got) {
            assert!((a - b).abs() < 1e-6, "fk {j:?}: SDK {want:?} ours {got:?}");
        }
    }
}

/// piper_sdk 0.6.2's output from an earlier, independent recording (on
/// python-can's `virtual` bus), transcribed by hand: each SDK call and the
/// frames it sent.
const RESEARCH_TX: &[(&str, &[&str], &[&str])] = &[
    ("enable-arm", &["7"], &["471#0702000000000000"]),
    ("disable-arm", &["7"], &["471#0701000000000000"]),
    ("enable-arm", &["3"], &["471#0302000000000000"]),
    (
        "motion-ctrl-2",
        &["0x01", "0x01", "100", "0x00"],
        &["151#0101640000000000"],
    ),
    (
        "motion-ctrl-2",
        &["0x01", "0x00", "50", "0x00"],
        &["151#0100320000000000"],
    ),
    (
        "motion-ctrl-2",
        &["0x01", "0x01", "30", "0xAD"],
        &["151#01011EAD00000000"],
    ),
    (
        "mode-ctrl",
        &["0x01", "0x02", "20"],
        &["151#0102140000000000"],
    ),
    (
        "motion-ctrl-1",
        &["0x01", "0", "0"],
        &["150#0100000000000000"],
    ),
    ("emergency-stop", &["0x02"], &["150#0200000000000000"]),
    ("reset-piper", &[], &["150#0200000000000000"]),
    (
        "joint-ctrl",
        &["0", "0", "0", "0", "0", "0"],
        &[
            "155#0000000000000000",
            "156#0000000000000000",
            "157#0000000000000000",
        ],
    ),
    (
        "joint-ctrl",
        &["11459", "11459", "-11459", "17189", "-11459", "28648"],
        &[
            "155#00002CC300002CC3",
            "156#FFFFD33D00004325",
            "157#FFFFD33D00006FE8",
        ],
    ),
    (
        "joint-ctrl",
        &["1", "-1", "90000", "-90000", "2147483647", "-2147483648"],
        &[
            "155#00000001FFFFFFFF",
            "156#00015F90FFFEA070",
            "157#7FFFFFFF80000000",
        ],
    ),
    (
        "gripper-ctrl",
        &["0", "1000", "0x01", "0"],
        &["159#0000000003E80100"],
    ),
    (
        "gripper-ctrl",
        &["80000", "1000", "0x01", "0"],
        &["159#0001388003E80100"],
    ),
    (
        "gripper-ctrl",
        &["50000", "2500", "0x03", "0"],
        &["159#0000C35009C40300"],
    ),
    (
        "gripper-ctrl",
        &["0", "0", "0x00", "0xAE"],
        &["159#00000000000000AE"],
    ),
    (
        "end-pose-ctrl",
        &["57000", "0", "215000", "0", "85000", "0"],
        &[
            "152#0000DEA800000000",
            "153#000347D800000000",
            "154#00014C0800000000",
        ],
    ),
    (
        "end-pose-ctrl",
        &["-1000", "250500", "300000", "-179999", "1", "-90000"],
        &[
            "152#FFFFFC180003D284",
            "153#000493E0FFFD40E1",
            "154#00000001FFFEA070",
        ],
    ),
    (
        "joint-mit-ctrl",
        &["1", "0.5", "0.0", "10.0", "0.8", "0.0"],
        &["15A#851E7FF0519477F6"],
    ),
    (
        "joint-mit-ctrl",
        &["6", "-1.0", "2.0", "50.0", "1.0", "3.0"],
        &["15F#75C285A199999AF9"],
    ),
    (
        "master-slave-config",
        &["0xFC", "0", "0", "0"],
        &["470#FC00000000000000"],
    ),
    (
        "search-piper-firmware-version",
        &[],
        &["4AF#0100000000000000"],
    ),
    (
        "piper-init",
        &[],
        &[
            "472#0101000000000000",
            "472#0201000000000000",
            "472#0301000000000000",
            "472#0401000000000000",
            "472#0501000000000000",
            "472#0601000000000000",
            "472#0102000000000000",
            "472#0202000000000000",
            "472#0302000000000000",
            "472#0402000000000000",
            "472#0502000000000000",
            "472#0602000000000000",
            "4AF#0100000000000000",
        ],
    ),
];

#[test]
fn research_file_tx_vectors() {
    for (call, args, want) in RESEARCH_TX {
        let args: Vec<String> = args.iter().map(|s| s.to_string()).collect();
        let got: Vec<String> = sdk::frames(call, &args)
            .unwrap_or_else(|e| panic!("{call}: {e}"))
            .iter()
            .map(CanFrame::to_string)
            .collect();
        assert_eq!(got, *want, "{call} {args:?}");
    }
}

/// The same recording's RX side: injected frame → values the SDK's reader
/// decoded.
#[test]
fn research_file_rx_vectors() {
    let cases: &[(&str, Value)] = &[
        (
            "2A1#0100010000000201",
            serde_json::json!({"ctrl_mode": 1, "ctrl_mode_name": "CAN_CTRL", "arm_status": 0, "mode_feed": 1,
                "mode_feed_name": "MOVE_J", "teach_status": 0, "motion_status": 0, "trajectory_num": 0, "err_code": 513,
                "err_status": {"joint_2_angle_limit": true, "communication_status_joint_1": true,
                               "joint_1_angle_limit": false, "communication_status_joint_2": false}}),
        ),
        (
            "2A2#0000DEA8FFFFFB2E",
            serde_json::json!({"X_axis": 57000, "Y_axis": -1234}),
        ),
        (
            "2A3#000347D80002BF1F",
            serde_json::json!({"Z_axis": 215000, "RX_axis": 179999}),
        ),
        (
            "2A4#00014C08FFFEA070",
            serde_json::json!({"RY_axis": 85000, "RZ_axis": -90000}),
        ),
        (
            "2A5#00002CC3FFFFD33D",
            serde_json::json!({"joint_1": 11459, "joint_2": -11459}),
        ),
        (
            "2A6#FFFEA07000004325",
            serde_json::json!({"joint_3": -90000, "joint_4": 17189}),
        ),
        (
            "2A7#FFFFD33D00006FE8",
            serde_json::json!({"joint_5": -11459, "joint_6": 28648}),
        ),
        (
            "2A8#00013880FA244100",
            serde_json::json!({"grippers_angle": 80000, "grippers_effort": -1500, "status_code": 0x41,
                "foc_status": {"driver_enable_status": true, "voltage_too_low": true, "motor_overheating": false}}),
        ),
        (
            "251#FC1805DCFFFFCFC7",
            serde_json::json!({"motor_speed": -1000, "current": 1500, "pos": -12345, "effort": 1771.875}),
        ),
        (
            "261#00F00023284001F4",
            serde_json::json!({"vol": 240, "foc_temp": 35, "motor_temp": 40, "foc_status_code": 0x40,
                "foc_status": {"driver_enable_status": true}, "bus_current": 500}),
        ),
    ];
    for (text, want) in cases {
        let f: CanFrame = text.parse().expect("frame");
        let fb = Feedback::decode(&f).unwrap_or_else(|e| panic!("{text}: {e}"));
        assert_fields_match(text, want, &fb.to_json());
    }
}
