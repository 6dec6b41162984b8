//! Damiao 0x7FF management frames and register replies against the
//! vendor's own `dmcan` SDK 0.1.3.5 (`scripts/make-damiao-register-fixtures.py`).

use foresight_drivers::can::damiao_registers::{self as regs, Management, RegisterValue};
use foresight_drivers::can::{CanFrame, DecodeError};

fn fixtures() -> Vec<serde_json::Value> {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/damiao_register_frames.json");
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    v["frames"].as_array().unwrap().clone()
}

fn frame(f: &serde_json::Value) -> CanFrame {
    let hex = f["data"].as_str().unwrap();
    let data: Vec<u8> = (0..16).step_by(2).map(|i| u8::from_str_radix(&hex[i..i + 2], 16).unwrap()).collect();
    CanFrame::new(f["id"].as_u64().unwrap() as u32, &data)
}

fn value(register: u8, v: &serde_json::Value) -> RegisterValue {
    match regs::holds_integer(register) {
        true => RegisterValue::Integer(v.as_u64().unwrap() as u32),
        false => RegisterValue::Float(v.as_f64().unwrap() as f32),
    }
}

#[test]
fn management_frames_match_the_vendors_sdk_and_decode_back() {
    let mut checked = 0;
    for f in fixtures().iter().filter(|f| f["kind"] == "management") {
        let slave_id = f["slave_id"].as_u64().unwrap() as u16;
        let register = f["register"].as_u64().unwrap_or(0) as u8;
        let m = match f["message"].as_str().unwrap() {
            "read-register" => Management::ReadRegister { slave_id, register },
            "write-register" => Management::WriteRegister { slave_id, register, value: value(register, &f["value"]) },
            "store" => Management::Store { slave_id },
            "refresh" => Management::Refresh { slave_id },
            other => panic!("{other}"),
        };
        assert_eq!(regs::encode(&m), frame(f), "{}", f["name"]);
        assert_eq!(regs::decode(&frame(f)), Ok(m), "{}", f["name"]);
        checked += 1;
    }
    assert_eq!(checked, 5);
}

#[test]
fn register_replies_read_as_the_sdk_reads_them() {
    let mut checked = 0;
    for f in fixtures().iter().filter(|f| f["kind"] == "register-reply") {
        let r = regs::register_reply(&frame(f)).unwrap_or_else(|| panic!("{}", f["name"]));
        let register = f["register"].as_u64().unwrap() as u8;
        assert_eq!((r.slave_id, r.register, r.written), (1, register, false));
        assert_eq!(r.value, value(register, &f["value"]), "{}", f["name"]);
        assert_eq!(regs::encode_register_reply(0x11, &r), frame(f));
        checked += 1;
    }
    assert_eq!(checked, 4);
}

#[test]
fn unknown_commands_and_other_ids_are_named() {
    let f = CanFrame::new(0x7FF, &[1, 0, 0x42, 21, 0, 0, 0, 0]);
    assert_eq!(regs::decode(&f), Err(DecodeError::UnknownCode { id: 0x7FF, code: 0x42 }));
    assert_eq!(regs::decode(&CanFrame::new(0x011, &[0; 8])), Err(DecodeError::UnknownId { id: 0x011 }));
    // An MIT status reply is not a register reply.
    assert_eq!(regs::register_reply(&CanFrame::new(0x011, &[0x11, 0x7F, 0xFF, 0x7F, 0xF7, 0xFF, 0x1E, 0x1C])), None);
}
