//! The ALOHA simulation through embedded Python (needs the project's .venv:
//! scripts/bootstrap.sh installs it).

use std::sync::{Mutex, MutexGuard};

use foresight_drivers::sim::{demonstrate, AlohaTask, EndEffectorWorld, JointWorld, EPISODE_STEPS, MAX_REWARD};

/// One simulation at a time: a process drives MuJoCo (and its GL contexts)
/// from one thread, as the nodes do.
fn one_at_a_time() -> MutexGuard<'static, ()> {
    static LOCK: Mutex<()> = Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

/// Plays a demonstration in the joint-space task, as a follower would.
fn replay(task: AlohaTask, seed: u32) -> (u8, Vec<[f32; 14]>) {
    let mut ee = EndEffectorWorld::new(task).unwrap();
    let demo = demonstrate(&mut ee, seed).unwrap();
    assert_eq!(demo.joints.len(), EPISODE_STEPS + 1);
    let mut world = JointWorld::new(task).unwrap();
    let objects = world.reset(seed).unwrap();
    assert_eq!(objects, demo.objects, "both worlds place the objects by the same seed");
    let mut best = 0;
    for q in &demo.joints {
        best = best.max(world.step(q).unwrap());
    }
    (best, demo.joints)
}

#[test]
fn a_scripted_transfer_succeeds() {
    let _one = one_at_a_time();
    let (reward, _) = replay(AlohaTask::TransferCube, 0);
    assert_eq!(reward, MAX_REWARD);
}

#[test]
fn a_scripted_insertion_succeeds() {
    let _one = one_at_a_time();
    let (reward, _) = replay(AlohaTask::Insertion, 0);
    assert_eq!(reward, MAX_REWARD);
}

#[test]
fn the_same_seed_gives_the_same_episode() {
    let _one = one_at_a_time();
    let mut ee = EndEffectorWorld::new(AlohaTask::TransferCube).unwrap();
    let a = demonstrate(&mut ee, 7).unwrap();
    let b = demonstrate(&mut ee, 7).unwrap();
    assert_eq!(a.objects, b.objects);
    assert_eq!(a.joints, b.joints);
    let c = demonstrate(&mut ee, 8).unwrap();
    assert_ne!(a.objects, c.objects);
}

#[test]
fn the_joint_world_follows_commands_and_renders() {
    let _one = one_at_a_time();
    let mut world = JointWorld::new(AlohaTask::TransferCube).unwrap();
    world.reset(1).unwrap();
    let start = world.qpos().unwrap();
    let mut target = start;
    target[0] += 0.3; // left waist
    for _ in 0..50 {
        world.step(&target).unwrap();
    }
    let q = world.qpos().unwrap();
    assert!((q[0] - target[0]).abs() < 0.05, "waist at {} for {}", q[0], target[0]);
    assert!((q[7] - start[7]).abs() < 0.01, "the right arm stays");
    let mut img = vec![0u8; 64 * 48 * 3];
    world.render_into("top", 64, 48, false, &mut img).unwrap();
    assert!(img.iter().any(|&b| b != img[0]), "a real picture");
    assert!(world.render_into("top", 64, 48, false, &mut [0u8; 10]).is_err());
}
