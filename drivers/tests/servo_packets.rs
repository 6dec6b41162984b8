//! The servo protocols against packets the vendors' own SDKs made
//! (`scripts/make-servo-fixtures.py`: ROBOTIS dynamixel-sdk 4.1.0, Feetech
//! feetech-servo-sdk 1.0.0): every instruction encodes to the SDK's bytes,
//! every reply decodes to the values the SDK read from it.

use foresight_drivers::servo::{dynamixel, feetech, PacketError};

struct Fixture {
    protocol: String,
    name: String,
    kind: String,
    bytes: Vec<u8>,
    id: u8,
    instruction: Option<u8>,
    error: Option<u8>,
    params: Vec<u8>,
    raw: serde_json::Value,
}

fn hex(s: &str) -> Vec<u8> {
    (0..s.len()).step_by(2).map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap()).collect()
}

fn fixtures() -> Vec<Fixture> {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/servo_packets.json");
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let list = v["packets"].as_array().unwrap();
    assert!(list.len() >= 20, "{path}: {} packets", list.len());
    list.iter()
        .map(|p| Fixture {
            protocol: p["protocol"].as_str().unwrap().into(),
            name: p["name"].as_str().unwrap().into(),
            kind: p["kind"].as_str().unwrap().into(),
            bytes: hex(p["hex"].as_str().unwrap()),
            id: p["id"].as_u64().unwrap() as u8,
            instruction: p["instruction"].as_u64().map(|i| i as u8),
            error: p["error"].as_u64().map(|e| e as u8),
            params: hex(p["params"].as_str().unwrap()),
            raw: p.clone(),
        })
        .collect()
}

#[test]
fn instructions_match_the_vendors_sdks_byte_for_byte() {
    let mut checked = 0;
    for f in fixtures().iter().filter(|f| f.kind == "instruction") {
        let ours = match f.protocol.as_str() {
            "dynamixel2" => dynamixel::encode(f.id, f.instruction.unwrap(), &f.params),
            "feetech" => feetech::encode(f.id, f.instruction.unwrap(), &f.params),
            p => panic!("{}: protocol {p}", f.name),
        };
        assert_eq!(ours, f.bytes, "{} {}", f.protocol, f.name);
        checked += 1;
    }
    assert_eq!(checked, 15);
}

#[test]
fn the_packet_builders_make_the_sdks_packets() {
    use dynamixel::table as dt;
    use feetech::table as ft;
    let by_name = |protocol: &str, name: &str| {
        fixtures()
            .into_iter()
            .find(|f| f.protocol == protocol && f.name == name)
            .unwrap_or_else(|| panic!("{name}"))
            .bytes
    };
    let d = |name| by_name("dynamixel2", name);
    assert_eq!(dynamixel::ping(1), d("ping"));
    assert_eq!(dynamixel::read(3, dt::PRESENT_POSITION), d("read present position"));
    assert_eq!(dynamixel::write(7, dt::TORQUE_ENABLE, 1), d("write torque enable"));
    assert_eq!(dynamixel::write(1, dt::GOAL_POSITION, 2048), d("write goal position"));
    let goals = [(1, 2048), (2, 1024), (3, 3072), (4, 2000), (5, 2100), (6, 1500), (7, 4095)];
    assert_eq!(dynamixel::sync_write(dt::GOAL_POSITION, &goals), d("sync write goal position, 7 motors"));
    assert_eq!(
        dynamixel::sync_read(dt::PRESENT_POSITION, &[1, 2, 3, 4, 5, 6, 7]),
        d("sync read present position, 7 motors")
    );
    assert_eq!(dynamixel::bulk_read(&[(1, dt::PRESENT_POSITION), (2, dt::PRESENT_CURRENT)]), d("bulk read"));
    // A goal of 0x00FDFFFF: its bytes FF FF FD are followed by a stuffed FD.
    assert_eq!(dynamixel::write(2, dt::GOAL_POSITION, 0x00FD_FFFF), d("write with byte stuffing"));

    let f = |name| by_name("feetech", name);
    assert_eq!(feetech::ping(1), f("ping"));
    assert_eq!(feetech::read(3, ft::PRESENT_POSITION), f("read present position"));
    assert_eq!(feetech::write(6, ft::TORQUE_ENABLE, 1), f("write torque enable"));
    assert_eq!(feetech::write(1, ft::GOAL_POSITION, 2048), f("write goal position"));
    let goals = [(1, 2048), (2, 1000), (3, 3000), (4, 2047), (5, 1024), (6, 3500)];
    assert_eq!(feetech::sync_write(ft::GOAL_POSITION, &goals), f("sync write goal position, 6 motors"));
    assert_eq!(
        feetech::sync_read(ft::PRESENT_POSITION, &[1, 2, 3, 4, 5, 6]),
        f("sync read present position, 6 motors")
    );
}

#[test]
fn replies_decode_to_what_the_sdks_read() {
    let mut checked = 0;
    for f in fixtures().iter().filter(|f| f.kind == "status") {
        // Noise before the reply and the start of the next one after it.
        let mut stream = vec![0x00, 0xFF, 0x13];
        stream.extend_from_slice(&f.bytes);
        stream.extend_from_slice(&f.bytes[..3]);
        let (id, error, params, used) = match f.protocol.as_str() {
            "dynamixel2" => {
                let (s, used) = dynamixel::decode_status(&stream).unwrap().expect("whole");
                (s.id, s.error, s.params, used)
            }
            _ => {
                let (s, used) = feetech::decode_status(&stream).unwrap().expect("whole");
                (s.id, s.error, s.params, used)
            }
        };
        assert_eq!((id, error, &params), (f.id, f.error.unwrap(), &f.params), "{}", f.name);
        assert_eq!(used, 3 + f.bytes.len(), "{}", f.name);
        // Every prefix is incomplete, never an error.
        for n in 0..f.bytes.len() {
            let part = &f.bytes[..n];
            let r = match f.protocol.as_str() {
                "dynamixel2" => dynamixel::decode_status(part).map(|s| s.is_some()),
                _ => feetech::decode_status(part).map(|s| s.is_some()),
            };
            assert_eq!(r, Ok(false), "{}: {n} of {} bytes", f.name, f.bytes.len());
        }
        checked += 1;
    }
    assert_eq!(checked, 7);
}

#[test]
fn reply_values_alerts_and_signs() {
    let all = fixtures();
    let get = |name: &str| all.iter().find(|f| f.name == name).unwrap();
    let (s, _) =
        dynamixel::decode_status(&get("present position reply (multi-turn, negative)").bytes).unwrap().unwrap();
    assert_eq!(s.value(4), Ok(-123456));
    let (s, _) = dynamixel::decode_status(&get("ping reply (XM430-W350, firmware 52)").bytes).unwrap().unwrap();
    assert_eq!(dynamixel::model_numbered(s.value(2).unwrap() as u16).map(|m| m.name), Some("XM430-W350"));
    let (s, _) = dynamixel::decode_status(&get("reply with the alert bit").bytes).unwrap().unwrap();
    assert!(s.alert() && s.instruction_error().is_none());
    let (s, _) = dynamixel::decode_status(&get("reply with byte stuffing").bytes).unwrap().unwrap();
    assert_eq!(s.value(4), Ok(0x00FD_FFFF));
    assert_eq!(dynamixel::hardware_errors(0b10_0100), vec!["overheating", "overload"]);

    let f = get("present speed reply, negative (sign-magnitude)");
    let (s, _) = feetech::decode_status(&f.bytes).unwrap().unwrap();
    let raw = s.raw(2).unwrap() as u16;
    assert_eq!(feetech::from_sign_magnitude(raw, f.raw["sign_bit"].as_u64().unwrap() as u32), -100);
    assert_eq!(feetech::to_sign_magnitude(-100, 15), Some(raw));
    // A magnitude that needs the sign bit is refused, never wrapped.
    assert_eq!(feetech::to_sign_magnitude(-40000, 15), None);
    assert_eq!(feetech::to_sign_magnitude(1024, 10), None);
    let (s, _) = feetech::decode_status(&get("reply with the overload error").bytes).unwrap().unwrap();
    assert_eq!(feetech::errors(s.error), vec!["overload"]);
}

#[test]
fn corrupted_replies_name_the_motor_and_the_checksum() {
    let all = fixtures();
    for f in all.iter().filter(|f| f.kind == "status") {
        let mut bad = f.bytes.clone();
        let k = bad.len() - 2;
        bad[k] ^= 0x01;
        let r = match f.protocol.as_str() {
            "dynamixel2" => dynamixel::decode_status(&bad).map(|_| ()),
            _ => feetech::decode_status(&bad).map(|_| ()),
        };
        match r {
            Err(e @ PacketError::Checksum { id, .. }) => {
                assert_eq!(id, f.id, "{}", f.name);
                assert!(e.to_string().starts_with(&format!("motor {}: checksum", f.id)), "{e}");
            }
            other => panic!("{}: {other:?}", f.name),
        }
    }
    // An instruction where a reply belongs.
    let write = dynamixel::write(4, dynamixel::table::TORQUE_ENABLE, 1);
    assert_eq!(dynamixel::decode_status(&write), Err(PacketError::NotStatus { id: 4, instruction: 0x03 }));
    assert_eq!(dynamixel::decode_status(&dynamixel::ping(4)), Err(PacketError::NotStatus { id: 4, instruction: 0x01 }));
    // A length that cannot hold an instruction and the CRC.
    let short = [0xFF, 0xFF, 0xFD, 0x00, 0x04, 0x02, 0x00, 0x55, 0x00];
    assert_eq!(dynamixel::decode_status(&short), Err(PacketError::Length { id: 4, length: 2 }));
}
