"""Foresight's bridge to the ALOHA bimanual MuJoCo tasks.

The models, task definitions and rewards are gym-aloha's (the paper's
benchmark); the physics runs in dm_control. gym-aloha's gym environment
renders three cameras every step, so Foresight drives the tasks directly:
physics only, and the one camera it publishes, when it publishes it.

Loaded by the Rust sim node and scripted operator through pyo3; the Rust
side owns the control loop, the waypoints and the bus.
"""

import os

# MuJoCo picks its GL backend when dm_control is first imported; EGL renders
# offscreen with or without a display (Mesa's llvmpipe on CPU-only machines).
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
from dm_control import mujoco
from dm_control.mujoco.wrapper.mjbindings import enums

import gym_aloha.tasks.sim as joint_tasks
import gym_aloha.tasks.sim_end_effector as ee_tasks
from gym_aloha import utils
from gym_aloha.constants import ASSETS_DIR, DT, normalize_puppet_gripper_position

# task name -> (joint-space model, end-effector model, joint task, EE task)
TASKS = {
    "transfer-cube": (
        "bimanual_viperx_transfer_cube.xml",
        "bimanual_viperx_end_effector_transfer_cube.xml",
        joint_tasks.TransferCubeTask,
        ee_tasks.TransferCubeEndEffectorTask,
    ),
    "insertion": (
        "bimanual_viperx_insertion.xml",
        "bimanual_viperx_end_effector_insertion.xml",
        joint_tasks.InsertionTask,
        ee_tasks.InsertionEndEffectorTask,
    ),
}


def object_poses(task, seed):
    """The seeded object poses (7 per object: xyz + quat wxyz), flat."""
    if task == "transfer-cube":
        return np.asarray(utils.sample_box_pose(seed), dtype=np.float64)
    peg, socket = utils.sample_insertion_pose(seed)
    return np.concatenate([peg, socket]).astype(np.float64)


def _task(task):
    if task not in TASKS:
        raise ValueError(f"unknown ALOHA task `{task}`; known: {', '.join(TASKS)}")
    return TASKS[task]


class _World:
    def __init__(self, xml):
        self.physics = mujoco.Physics.from_xml_path(str(ASSETS_DIR / xml))
        self.substeps = int(round(DT / self.physics.timestep()))
        self._cameras = {}

    def render(self, camera, width, height, shadows):
        key = (camera, width, height)
        if key not in self._cameras:
            self._cameras[key] = mujoco.Camera(self.physics, height=height, width=width, camera_id=camera)
        cam = self._cameras[key]
        cam._scene.flags[enums.mjtRndFlag.mjRND_SHADOW] = 1 if shadows else 0
        return cam.render().tobytes()


class JointWorld(_World):
    """The joint-space task: 14-D joint targets in, qpos and reward out."""

    def __init__(self, task):
        xml, _, task_cls, _ = _task(task)
        super().__init__(xml)
        self.name = task
        self.task = task_cls(random=None)

    def reset(self, seed):
        poses = object_poses(self.name, seed)
        joint_tasks.BOX_POSE[0] = poses
        self.task.initialize_episode(self.physics)
        return poses.tolist()

    def step(self, action):
        self.task.before_step(np.asarray(action, dtype=np.float64), self.physics)
        self.physics.step(self.substeps)
        return int(self.task.get_reward(self.physics))

    def qpos(self):
        return self.task.get_qpos(self.physics).tolist()

    def qvel(self):
        return self.task.get_qvel(self.physics).tolist()


class EndEffectorWorld(_World):
    """The mocap end-effector task, used to turn waypoints into joints."""

    def __init__(self, task):
        _, xml, _, task_cls = _task(task)
        super().__init__(xml)
        self.name = task
        self.task = task_cls(random=None)

    def reset(self, seed):
        poses = object_poses(self.name, seed)
        with self.physics.reset_context():
            self.task.initialize_robots(self.physics)
            self.physics.data.qpos[16:] = poses
        return poses.tolist()

    def mocap(self):
        """Left then right: xyz + quat (wxyz) of each mocap body."""
        d = self.physics.data
        return np.concatenate([d.mocap_pos[0], d.mocap_quat[0], d.mocap_pos[1], d.mocap_quat[1]]).tolist()

    def step(self, action):
        """16-D: per arm xyz, quat wxyz, normalised gripper (left then right)."""
        self.task.before_step(np.asarray(action, dtype=np.float64), self.physics)
        self.physics.step(self.substeps)
        return int(self.task.get_reward(self.physics))

    def joints(self):
        """14-D joints, grippers as the normalised *commanded* opening (what
        a follower must be told), arms as measured."""
        q = self.task.get_qpos(self.physics)
        ctrl = self.physics.data.ctrl
        q[6] = normalize_puppet_gripper_position(ctrl[0])
        q[13] = normalize_puppet_gripper_position(ctrl[2])
        return q.tolist()
