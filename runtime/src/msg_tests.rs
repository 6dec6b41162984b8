//! The bus messages: layouts, and what their constructors keep.

use super::*;
use core::mem::{align_of, offset_of, size_of};

// The layouts are the wire format between processes built from the same
// source; they change only on purpose.
#[test]
fn layouts_are_fixed() {
    assert_eq!(size_of::<Header>(), 24);
    assert_eq!(size_of::<ArmState>(), 24 + 8 + 3 * 4 * MAX_JOINTS);
    assert_eq!(size_of::<ArmCommand>(), size_of::<ArmState>());
    assert_eq!(offset_of!(ArmState, position), 32);
    assert_eq!(size_of::<FrameHeader>(), 24 + 16);
    assert_eq!(size_of::<ActionChunk>(), (24 + 16 + 12 + 4 * MAX_ACTION_DIM * MAX_HORIZON).next_multiple_of(8));
    assert_eq!(size_of::<ImaginationScore>(), (24 + 16 + 4 + 6 * 4 * MAX_IMAGINED).next_multiple_of(8));
    assert_eq!(size_of::<ControlMode>(), 24 + 8 + 96);
    assert_eq!(align_of::<ActionChunk>(), 8);
}

#[test]
fn imagination_scores_survive_the_bus_message() {
    let s = ImaginationScores {
        imagined_db: vec![20.0, 18.5],
        ceiling_db: vec![30.0, 29.0],
        floor_db: vec![15.0, 12.0],
        imagined_moving_db: vec![Some(14.0), None],
        ceiling_moving_db: vec![Some(25.0), None],
        floor_moving_db: vec![Some(9.0), None],
    };
    let m = ImaginationScore::new(7, 100, &s);
    assert_eq!((m.frames, m.header.timestamp_ns), (2, 7));
    assert_eq!(m.scores(), s);
    let without = ImaginationScores { ceiling_db: vec![], ceiling_moving_db: vec![], ..s.clone() };
    assert_eq!(ImaginationScore::new(7, 100, &without).scores(), without, "no reconstruction: no ceiling");
}

#[test]
fn arm_state_keeps_only_its_joints() {
    let s = ArmState::new(&[0.1, 0.2, 0.3]);
    assert_eq!(s.positions(), &[0.1, 0.2, 0.3]);
    let too_many = [1.0f32; 20];
    assert_eq!(ArmState::new(&too_many).joint_count as usize, MAX_JOINTS);
}

#[test]
fn control_mode_reason_is_cut_on_a_char_boundary() {
    let long = "é".repeat(80); // 160 bytes
    let m = ControlMode::new(Mode::Hold, &long);
    assert!(m.reason().len() <= 96);
    assert!(m.reason().chars().all(|c| c == 'é'));
    assert_eq!(ControlMode::new(Mode::EStop, "key").reason(), "key");
}

#[test]
fn frame_payload_length_follows_format() {
    assert_eq!(FrameHeader::new(640, 480, PixelFormat::Rgb8).payload_len(), 640 * 480 * 3);
    assert_eq!(FrameHeader::new(64, 48, PixelFormat::Gray8).payload_len(), 64 * 48);
}
