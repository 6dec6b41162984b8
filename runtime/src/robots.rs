//! Joint facts of the robots Foresight knows by name.

/// Trossen ViperX 300 s (ALOHA's follower arms): waist, shoulder, elbow,
/// forearm roll, wrist angle, wrist rotate (rad), then the gripper
/// (normalised, 0 closed … 1 open). Limits are the simulation model's.
pub mod vx300s {
    pub const LOWER: [f32; 7] = [-3.14158, -1.85005, -1.76278, -3.14158, -1.8675, -3.14158, 0.0];
    pub const UPPER: [f32; 7] = [3.14158, 1.25664, 1.6057, 3.14158, 2.23402, 3.14158, 1.0];
    /// Index of the gripper joint.
    pub const GRIPPER: usize = 6;
    /// As ALOHA's datasets name them (`left_waist`, …, `left_gripper`).
    pub const JOINT_NAMES: [&str; 7] =
        ["waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper"];
}

/// AgileX Piper: six joints (rad), then the gripper stroke (m). Limits are
/// the vendor SDK's.
pub mod piper {
    #[allow(clippy::approx_constant)]
    pub const LOWER: [f32; 7] = [-2.6179, 0.0, -2.967, -1.745, -1.22, -2.09439, 0.0];
    #[allow(clippy::approx_constant)]
    pub const UPPER: [f32; 7] = [2.6179, 3.14, 0.0, 1.745, 1.22, 2.09439, 0.07];
    pub const GRIPPER: usize = 6;
    /// As the vendor's SDK names them.
    pub const JOINT_NAMES: [&str; 7] = ["joint1", "joint2", "joint3", "joint4", "joint5", "joint6", "gripper"];
}

/// A known robot's joint names, by its description's name.
pub fn joint_names(robot: &str) -> Option<&'static [&'static str]> {
    match robot {
        "vx300s" => Some(&vx300s::JOINT_NAMES),
        "piper" => Some(&piper::JOINT_NAMES),
        _ => None,
    }
}

/// Damiao motors the CAN driver knows (their MIT ranges live with it).
pub mod damiao {
    pub const MODELS: [&str; 9] =
        ["DM4310", "DM4310_48V", "DM4340", "DM4340_48V", "DM6006", "DM8006", "DM8009", "DM10010L", "DM10010"];
}
