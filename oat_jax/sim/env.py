"""Pure, batched MJX environment over the shared tabletop scene.

API
---
- ``State``: pytree, every field batched over B envs: ``data`` (mjx.Data), ``task_id`` (B,)
  int32, ``t`` (B,) int32 control steps taken, ``success`` (B,) bool, ``done`` (B,) bool,
  ``goals`` (B, G) bool (per-goal progress), ``gripper_px`` (B, 2) float32 TCP pixel (x =
  column, y = row, origin top-left, at ``Env.image_size``), ``gripper_visible`` (B,) bool,
  ``ee_pos`` (B, 3) TCP world position, ``ee_yaw`` (B,), ``gripper_state`` (B, 2) finger
  slides (m, 0 = closed, ``scene.FINGER_OPEN`` = open).
- ``Env(model=None, image_size=224, control_hz=10.0, substeps=None, horizon_scale=1.0)`` with
  ``reset(rng, task_ids (B,)) -> State``, ``reset_to(qpos (B, nq), task_ids (B,)) -> State``
  (e.g. with ``tasks.eval_init_states``), ``step(state, action (B, 7)) -> State``,
  ``project(points (..., 3)) -> (px (..., 2), visible (...))``. All are pure and jit-able
  (``jax.jit(env.step)``); batches may mix tasks.
- ``project(points, cam_pos, cam_mat, fovy_deg, height, width)``: the pinhole formula of a
  MuJoCo camera (docs/environment.md).
- ``stability_check(envs=256, steps=2000)`` / ``python -m oat_jax.sim.env --envs 256
  --steps 2000``: random actions, reports NaNs and the largest velocity.

Actions (B, 7) = ``[dx, dy, dz, droll, dpitch, dyaw, gripper]``, clipped to [-1, 1], like
LIBERO's delta end-effector actions: the TCP position target moves by ``dx * POS_SPEED /
control_hz`` metres per step (0.02 m at 10 Hz) along world x (image right), y (away from the
camera), z (up); ``dyaw`` turns the yaw target by ``YAW_SPEED / control_hz`` rad per unit.
droll and dpitch are accepted and ignored (this gripper only yaws). The target never leads
the TCP by more than ``MAX_LEAD`` (bounded force when blocked) and stays inside
``scene.WORKSPACE_LO/HI``. gripper: -1 = open, +1 = closed, in between = partly open (each
finger's target is ``FINGER_OPEN * (1 - g) / 2``).

Physics: ``scene.TIMESTEP`` (0.01 s, implicitfast), so 10 substeps per control step at 10 Hz.
``done = success | t >= horizon``; once done, ``step`` returns the state unchanged. Horizons
are defined at 10 Hz (``tasks.Task.horizon``) and scale with ``control_hz``; ``horizon_scale``
multiplies them (a diagnostic: would more time help? The benchmark is at 1).
``gripper_visible`` is "in front of the camera and inside the image" (occlusion ignored).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from oat_jax.sim import scene, tasks

POS_SPEED = 0.2  # m/s at |d| = 1
YAW_SPEED = 1.5  # rad/s at |dyaw| = 1
MAX_LEAD = 0.04  # max distance of the position target from the TCP (m)
MAX_YAW_LEAD = 0.5  # rad
YAW_LIMIT = 3.1  # |yaw target| bound (rad), inside the actuator's ctrlrange
TASK_HZ = 10.0  # the rate at which tasks.Task.horizon is counted


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class State:
    """Batched env state; see the module docstring for shapes."""

    data: mjx.Data
    task_id: jax.Array
    t: jax.Array
    success: jax.Array
    done: jax.Array
    goals: jax.Array
    gripper_px: jax.Array
    gripper_visible: jax.Array
    ee_pos: jax.Array
    ee_yaw: jax.Array
    gripper_state: jax.Array


def project(
    points: jax.Array,
    cam_pos: jax.Array,
    cam_mat: jax.Array,
    fovy_deg: float,
    height: int,
    width: int,
) -> tuple[jax.Array, jax.Array]:
    """World points (..., 3) -> pixels (..., 2) float32 (x = column, y = row) and visibility.

    cam_pos (3,), cam_mat (3, 3) = MuJoCo's cam_xmat (columns: camera x, y, z in world; the
    camera looks along -z, y up). fovy is vertical. visible: in front and inside the image."""
    c = (points - cam_pos) @ cam_mat
    f = 0.5 * height / math.tan(math.radians(fovy_deg) / 2)
    depth = -c[..., 2]
    safe = jnp.where(depth > 1e-6, depth, 1e-6)
    u = 0.5 * width + f * c[..., 0] / safe
    v = 0.5 * height - f * c[..., 1] / safe
    px = jnp.stack([u, v], -1).astype(jnp.float32)
    visible = (depth > 1e-6) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    return px, visible


class Env:
    """Batched tabletop env. Holds static config only; every method is a pure function.

    model: the scene's MjModel (default ``scene.build_model()``; pass a copy to change solver
    options or the timestep, not the bodies: tasks index the default scene's addresses).
    image_size: int or (H, W) of the images ``gripper_px`` refers to. substeps: physics steps
    per control step (default ``1 / (control_hz * timestep)``). horizon_scale: each task's
    horizon times this (rounded up)."""

    def __init__(
        self,
        model: mujoco.MjModel | None = None,
        image_size: int | tuple[int, int] = 224,
        control_hz: float = 10.0,
        substeps: int | None = None,
        horizon_scale: float = 1.0,
    ):
        if not horizon_scale > 0:
            raise ValueError(f"horizon_scale must be > 0; got {horizon_scale}")
        self.mj_model = scene.build_model() if model is None else model
        self.model = mjx.put_model(self.mj_model)
        dt = float(self.mj_model.opt.timestep)
        if substeps is None:
            substeps = round(1.0 / (control_hz * dt))
        if substeps < 1 or abs(substeps * dt * control_hz - 1.0) > 0.01:
            raise ValueError(
                f"control_hz={control_hz} needs substeps * timestep = 1 / control_hz; "
                f"got substeps={substeps}, timestep={dt}"
            )
        self.control_hz = float(control_hz)
        self.substeps = int(substeps)
        h, w = (image_size, image_size) if isinstance(image_size, int) else image_size
        self.image_size = (int(h), int(w))
        self.info = scene.scene_info(model)
        self.table = tasks.task_table()
        self.horizon_scale = float(horizon_scale)
        scale = (control_hz / TASK_HZ) * self.horizon_scale
        self.horizon = jnp.ceil(self.table.horizon * scale).astype(jnp.int32)
        d = mujoco.MjData(self.mj_model)
        mujoco.mj_forward(self.mj_model, d)  # cam_xpos comes from mj_camlight
        cam = self.info.camera_id
        self.cam_pos = jnp.asarray(d.cam_xpos[cam], jnp.float32)  # fixed camera
        self.cam_mat = jnp.asarray(d.cam_xmat[cam].reshape(3, 3), jnp.float32)
        self.fovy = float(self.mj_model.cam_fovy[cam])
        self.pos_step = POS_SPEED / control_hz
        self.yaw_step = YAW_SPEED / control_hz
        self._grip = jnp.asarray(self.info.gripper_qpos)
        self._lo = jnp.asarray(scene.WORKSPACE_LO, jnp.float32)
        self._hi = jnp.asarray(scene.WORKSPACE_HI, jnp.float32)

    # --- observation ---------------------------------------------------------------------
    def project(self, points: jax.Array) -> tuple[jax.Array, jax.Array]:
        """World points (..., 3) -> (pixels (..., 2), visible (...)) at ``image_size``."""
        return project(points, self.cam_pos, self.cam_mat, self.fovy, *self.image_size)

    def _observe(self, d: mjx.Data, task_id: jax.Array, t: jax.Array) -> State:
        """Single-env State from kinematics-consistent data."""
        ee = d.site_xpos[self.info.tcp_site]
        px, vis = self.project(ee)
        goals = tasks.goals_satisfied(self.table, task_id, d.qpos)
        success = jnp.all(goals)
        done = success | (t >= self.horizon[task_id])
        return State(
            data=d,
            task_id=task_id,
            t=t,
            success=success,
            done=done,
            goals=goals,
            gripper_px=px,
            gripper_visible=vis,
            ee_pos=ee,
            ee_yaw=d.qpos[self._grip[3]],
            gripper_state=d.qpos[self._grip[4:]],
        )

    # --- reset -----------------------------------------------------------------------------
    def reset(self, rng: jax.Array, task_ids: jax.Array) -> State:
        """rng: a PRNG key; task_ids (B,) int -> State at t = 0 (B envs, tasks may differ)."""
        task_ids = jnp.asarray(task_ids, jnp.int32)
        keys = jax.random.split(rng, task_ids.shape[0])
        qpos = jax.vmap(tasks.sample_init_qpos, in_axes=(None, 0, 0))(self.table, task_ids, keys)
        return self.reset_to(qpos, task_ids)

    def reset_to(self, qpos: jax.Array, task_ids: jax.Array) -> State:
        """qpos (B, nq) (e.g. from ``tasks.eval_init_states``), task_ids (B,) -> State at t = 0."""
        qpos = jnp.asarray(qpos, jnp.float32)
        task_ids = jnp.asarray(task_ids, jnp.int32)
        if qpos.ndim != 2 or qpos.shape[1] != self.mj_model.nq:
            raise ValueError(f"qpos must be (B, {self.mj_model.nq}); got {qpos.shape}")
        if task_ids.shape != qpos.shape[:1]:
            raise ValueError(f"task_ids must be ({qpos.shape[0]},); got {task_ids.shape}")

        def one(q, task_id):
            d = mjx.make_data(self.model)
            d = d.replace(qpos=q, ctrl=q[self._grip])
            d = mjx.kinematics(self.model, d)  # the step recomputes the rest from qpos/qvel/ctrl
            return self._observe(d, task_id, jnp.int32(0))

        return jax.vmap(one)(qpos, task_ids)

    # --- step ------------------------------------------------------------------------------
    def _ctrl(self, d: mjx.Data, action: jax.Array) -> jax.Array:
        """Actuator targets (6,) after one (7,) action; see the module docstring."""
        a = jnp.clip(jnp.nan_to_num(action), -1.0, 1.0)
        q = d.qpos[self._grip]
        tcp, yaw = q[:3], q[3]
        pos = d.ctrl[:3] + a[:3] * self.pos_step
        pos = jnp.clip(pos, tcp - MAX_LEAD, tcp + MAX_LEAD)
        pos = jnp.clip(pos, self._lo, self._hi)
        yaw_t = d.ctrl[3] + a[5] * self.yaw_step
        yaw_t = jnp.clip(
            jnp.clip(yaw_t, yaw - MAX_YAW_LEAD, yaw + MAX_YAW_LEAD), -YAW_LIMIT, YAW_LIMIT
        )
        finger = scene.FINGER_OPEN * (1.0 - a[6]) / 2.0
        return jnp.concatenate([pos, yaw_t[None], jnp.stack([finger, finger])])

    def _step_one(self, s: State, action: jax.Array) -> State:
        d = s.data.replace(ctrl=self._ctrl(s.data, action))
        d = jax.lax.fori_loop(0, self.substeps, lambda _, x: mjx.step(self.model, x), d)
        d = mjx.kinematics(self.model, d)  # positions of the final qpos (for obs and rendering)
        new = self._observe(d, s.task_id, s.t + 1)
        return jax.tree.map(lambda old, x: jnp.where(s.done, old, x), s, new)

    def step(self, state: State, action: jax.Array) -> State:
        """state (B envs), action (B, 7) float -> next State (frozen where already done)."""
        if action.ndim != 2 or action.shape[1] != 7:
            raise ValueError(f"action must be (B, 7); got {action.shape}")
        return jax.vmap(self._step_one)(state, action)


def stability_check(
    envs: int = 256, steps: int = 2000, seed: int = 0, chunk: int = 100
) -> dict[str, float]:
    """Random actions on ``envs`` mixed-task envs for ``steps`` control steps (episodes never
    end): returns the NaN count, max |qvel| and the lowest / farthest object position."""
    env = Env()
    ids = jnp.arange(envs, dtype=jnp.int32) % len(tasks.all_tasks())
    info = env.info

    @jax.jit
    def run(s, key):
        def body(s, k):
            s = dataclasses.replace(s, t=jnp.zeros_like(s.t), done=jnp.zeros_like(s.done))
            a = jax.random.uniform(k, (envs, 7), minval=-1.0, maxval=1.0)
            s = env.step(s, a)
            return s, jnp.max(jnp.abs(s.data.qvel))

        return jax.lax.scan(body, s, jax.random.split(key, chunk))

    s = env.reset(jax.random.key(seed), ids)
    vmax, nan = 0.0, 0
    for i in range(0, steps, chunk):
        s, v = run(s, jax.random.fold_in(jax.random.key(seed + 1), i))
        q = np.asarray(s.data.qpos)
        nan += int((~np.isfinite(q)).any(1).sum())
        vmax = max(vmax, float(np.nanmax(np.asarray(v))))
    pos = q[:, info.object_qpos[:, None] + np.arange(3)]
    return dict(
        nan_envs=nan,
        max_abs_qvel=vmax,
        min_object_z=float(np.nanmin(pos[..., 2])),
        max_object_xy=float(np.nanmax(np.abs(pos[..., :2]))),
    )


def _main() -> None:
    import argparse
    import time

    ap = argparse.ArgumentParser(description="Random-action stability check.")
    ap.add_argument("--envs", type=int, default=256)
    ap.add_argument("--steps", type=int, default=2000)
    args = ap.parse_args()
    if args.envs < 1 or args.steps < 1:
        raise ValueError(f"--envs and --steps must be >= 1; got {args.envs}, {args.steps}")
    t0 = time.time()
    print(stability_check(args.envs, args.steps), f"{time.time() - t0:.0f} s")


if __name__ == "__main__":
    from oat_jax import cli

    cli.run_main(_main)
