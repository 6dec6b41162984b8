//! Joint facts of the robots Foresight knows by name.

/// Trossen ViperX 300 s (ALOHA's follower arms): waist, shoulder, elbow,
/// forearm roll, wrist angle, wrist rotate (rad), then the gripper
/// (normalised, 0 closed … 1 open). Limits are the simulation model's.
pub mod vx300s {
    pub const LOWER: [f32; 7] = [-3.14158, -1.85005, -1.76278, -3.14158, -1.8675, -3.14158, 0.0];
    pub const UPPER: [f32; 7] = [3.14158, 1.25664, 1.6057, 3.14158, 2.23402, 3.14158, 1.0];
    /// Index of the gripper joint.
    pub const GRIPPER: usize = 6;
}
