//! The Piper's MIT joint commands (0x15A–0x15F) against frames AgileX's own
//! `piper_sdk` 0.6.2 packed (`scripts/make-piper-mit-fixtures.py`), and the
//! enumerated fields `can encode` sends.

use foresight_drivers::can::piper::{self, JointMit, Message};
use foresight_drivers::can::{CanFrame, DecodeError};

fn fixtures() -> Vec<serde_json::Value> {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/piper_mit_frames.json");
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    v["frames"].as_array().unwrap().clone()
}

fn hex(s: &str) -> Vec<u8> {
    (0..s.len()).step_by(2).map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap()).collect()
}

#[test]
fn mit_commands_match_the_vendors_sdk_byte_for_byte_and_read_back() {
    let all = fixtures();
    assert_eq!(all.len(), 6);
    for f in &all {
        let m = JointMit {
            joint: f["joint"].as_u64().unwrap() as u8,
            position_rad: f["position_rad"].as_f64().unwrap(),
            velocity_rad_s: f["velocity_rad_s"].as_f64().unwrap(),
            kp: f["kp"].as_f64().unwrap(),
            kd: f["kd"].as_f64().unwrap(),
            torque_nm: f["torque_nm"].as_f64().unwrap(),
        };
        assert!(m.out_of_range().is_empty(), "{m:?}");
        let frame = piper::encode(&Message::JointMit(m));
        assert_eq!(
            (frame.id, frame.bytes().to_vec()),
            (f["id"].as_u64().unwrap() as u32, hex(f["data"].as_str().unwrap())),
            "{f}"
        );
        // Decoding gives the values back to within one step of each field.
        let Ok(Message::JointMit(back)) = piper::decode(&frame) else { panic!("{frame}") };
        assert_eq!(back.joint, m.joint);
        for (got, want, step) in [
            (back.position_rad, m.position_rad, 25.0 / 65535.0),
            (back.velocity_rad_s, m.velocity_rad_s, 90.0 / 4095.0),
            (back.kp, m.kp, 500.0 / 4095.0),
            (back.kd, m.kd, 10.0 / 4095.0),
            (back.torque_nm, m.torque_nm, 16.0 / 255.0),
        ] {
            assert!((got - want).abs() <= step + 1e-9, "{got} vs {want} ({f})");
        }
    }
}

#[test]
fn a_corrupt_mit_checksum_and_out_of_range_values_are_caught() {
    let mut d = hex("8ca37600cca659fa");
    d[7] ^= 0x01;
    let frame = CanFrame::new(0x15B, &d);
    assert_eq!(piper::decode(&frame), Err(DecodeError::Checksum { id: 0x15B, expected: 0x0A, got: 0x0B }));
    let m = JointMit { joint: 1, position_rad: 13.0, torque_nm: -9.0, ..Default::default() };
    let bad = m.out_of_range();
    assert_eq!(bad.len(), 2, "{bad:?}");
    assert!(bad[0].contains("position_rad = 13") && bad[1].contains("torque_nm = -9"), "{bad:?}");
    // Clamped, never wrapped: a position above the range goes out as its top.
    let top = JointMit { joint: 1, position_rad: 12.5, ..Default::default() };
    assert_eq!(piper::encode(&Message::JointMit(m)).bytes()[..2], piper::encode(&Message::JointMit(top)).bytes()[..2]);
}

#[test]
fn enumerated_fields_to_send_must_be_codes_the_protocol_defines() {
    let read = |json: &str| serde_json::from_str::<Message>(json).map_err(|e| e.to_string());
    let e = read(r#"{"message": "motion-ctrl1", "emergency_stop": 3}"#).unwrap_err();
    assert!(e.contains("0x03 is not a EmergencyStop the protocol defines") && e.contains("resume (0x02)"), "{e}");
    let e = read(r#"{"message": "linkage-config", "role": "0xFB"}"#).unwrap_err();
    assert!(e.contains("0xfb is not a LinkageRole"), "{e}");
    assert!(read(r#"{"message": "linkage-config", "role": "0xFA"}"#).is_ok());
    // Decoding still keeps a newer firmware's code.
    let frame = CanFrame::new(0x150, &[0x03, 0, 0, 0, 0, 0, 0, 0]);
    assert!(matches!(piper::decode(&frame), Ok(Message::MotionCtrl1(_))));
}
