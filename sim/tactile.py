"""Fingertip 3-D force sensors and their noise models.

Each fingertip pad hangs on the distal phalanx by a fixed joint whose force/torque sensor is
enabled. PyBullet reports the reaction force of that joint in the pad frame (the RH8D fingertip
frame); it equals minus the contact force on the pad (it agrees with the summed contact points
within 0.01 N, friction included), so the sensor reads ``-reaction`` [N] -> mN. The pad's own
weight (4 g, ~40 mN) is taken out (a sensor zeroed in free air).

A reading is the mean over the physics steps of one recorded step (the sensor's own filtering),
then a noise model (:data:`NOISE_MODELS`, chosen by name) is applied:

    reading = gain * force + bias + additive,   gain ~ N(1, multiplicative) per step and axis,
    additive ~ N(0, additive_mN), bias ~ N(0, bias_mN) drawn once per demonstration and axis.

The sensors also judge their own readings (noise free, per recorded step): a fingertip force
above :data:`PHANTOM_N` while that pad touches nothing (no PyBullet contact point on it with
penetration or normal force, in any physics step of the recorded step), or above the ceiling of
what the finger's motors can press with (:meth:`sim.robot.Robot.force_ceiling`), is not touch;
:meth:`TactileSensors.failure` names the first such reading. A demonstration with one is a failed
demonstration (the pad's reaction also carries its own inertia: a jerk of the arm reads as force).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .robot import FINGERS

PHANTOM_N = 0.5     # [N] a fingertip reading above this with nothing in contact is not touch


@dataclass(frozen=True)
class SensorNoise:
    """Noise of a fingertip sensor: relative gain noise, additive white noise, per-run offset."""

    multiplicative: float = 0.0     # std of the relative gain error per reading
    additive_mN: float = 0.0        # std of the additive white noise [mN]
    bias_mN: float = 0.0            # std of a constant offset per run and axis [mN]


# "default": a noisy low-cost sensor (the paper: "imprecise and produces tactile responses with
# very high noise"), "zero": exact forces for tests.
NOISE_MODELS = {
    "zero": SensorNoise(),
    "default": SensorNoise(multiplicative=0.04, additive_mN=40.0, bias_mN=20.0),
    "high": SensorNoise(multiplicative=0.10, additive_mN=100.0, bias_mN=50.0),
}


def noise_model(name_or_model) -> SensorNoise:
    if isinstance(name_or_model, SensorNoise):
        return name_or_model
    try:
        return NOISE_MODELS[str(name_or_model)]
    except KeyError:
        raise ValueError(f"unknown sensor noise {name_or_model!r}; known: {sorted(NOISE_MODELS)}") from None


class TactileSensors:
    """The five fingertip sensors of a :class:`sim.robot.Robot` (15 values, mN)."""

    def __init__(self, robot, noise="default", rng: np.random.Generator | None = None,
                 force_limit=None):
        self.robot = robot
        self.noise = noise_model(noise)
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.bias = self.rng.normal(0.0, 1.0, 15) * self.noise.bias_mN
        self._acc = np.zeros(15)
        self._n = 0
        p = robot.p
        self._pad_mass = np.array([p.getDynamicsInfo(robot.body, j)[0] for j in robot.pads])
        self._gravity = float(p.getPhysicsEngineParameters()["gravityAccelerationZ"])
        self.force_limit = (np.asarray(force_limit, dtype=float) * np.ones(5)
                            if force_limit is not None else robot.force_ceiling())
        self._pad_of = {j: k for k, j in enumerate(robot.pads)}
        self._touched = np.zeros(5, dtype=bool)
        self.step = 0                   # recorded steps read so far
        self.events: list[tuple[int, int, float, str]] = []   # (step, finger, force N, why)

    def _reaction(self) -> np.ndarray:
        states = self.robot.p.getJointStates(self.robot.body, self.robot.pads)
        return -np.array([s[2][:3] for s in states]).reshape(15)

    def _weight(self) -> np.ndarray:
        """(15,) what each pad's own weight adds to its reading, in its current orientation."""
        p, body = self.robot.p, self.robot.body
        out = np.empty(15)
        g = np.array([0.0, 0.0, self._gravity])
        for k, s in enumerate(p.getLinkStates(body, self.robot.pads)):
            R = np.array(p.getMatrixFromQuaternion(s[5])).reshape(3, 3)
            out[3 * k:3 * k + 3] = self._pad_mass[k] * (R.T @ g)
        return out

    def raw(self) -> np.ndarray:
        """(15,) contact force on each pad [N] in its fingertip frame, now (noise free)."""
        return self._reaction() - self._weight()

    def touching(self) -> np.ndarray:
        """(5,) whether each pad is in contact now: a PyBullet contact point on it that
        penetrates or carries normal force."""
        out = np.zeros(5, dtype=bool)
        r = self.robot
        for c in r.p.getContactPoints(bodyA=r.body):
            k = self._pad_of.get(c[3])
            if k is not None and (c[8] < 0.0 or c[9] > 0.0):
                out[k] = True
        return out

    def accumulate(self) -> None:
        """Call after every physics step of a recorded step."""
        self._acc += self._reaction()
        self._n += 1
        self._touched |= self.touching()

    def judge(self, f_mN: np.ndarray, touched: np.ndarray) -> None:
        """Note readings (noise free, (15,) mN) that are not touch (see the module text)."""
        force = np.linalg.norm(np.asarray(f_mN, dtype=float).reshape(5, 3), axis=1) / 1000.0
        for k in range(5):
            if force[k] > self.force_limit[k]:
                self.events.append((self.step, k, float(force[k]),
                                    f"above the motors' ceiling {self.force_limit[k]:.1f} N"))
            elif force[k] > PHANTOM_N and not touched[k]:
                self.events.append((self.step, k, float(force[k]), "nothing in contact"))

    def failure(self) -> str | None:
        """None if every reading so far was touch, else what the first one that was not is."""
        if not self.events:
            return None
        t, k, f, why = self.events[0]
        return (f"phantom force on the {FINGERS[k]} fingertip at step {t} ({f:.2f} N, {why}; "
                f"{len(self.events)} such readings)")

    def read(self) -> np.ndarray:
        """(15,) reading [mN] of the recorded step: mean of the accumulated steps, plus noise."""
        f = (self._acc / max(self._n, 1) - self._weight()) * 1000.0
        self.judge(f, self._touched)
        self._acc[:] = 0.0
        self._n = 0
        self._touched[:] = False
        self.step += 1
        n = self.noise
        if n.multiplicative or n.additive_mN or n.bias_mN:
            gain = 1.0 + self.rng.normal(0.0, 1.0, 15) * n.multiplicative
            f = gain * f + self.bias + self.rng.normal(0.0, 1.0, 15) * n.additive_mN
        return f


def noise_free_reading(robot) -> np.ndarray:
    """(15,) the fingertip forces [mN] now, without noise (what a success check judges)."""
    return TactileSensors(robot, "zero").raw() * 1000.0
