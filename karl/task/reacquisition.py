"""How the env's perception gets the object back after a loss, the way the real pipeline does.

The oracle (:mod:`karl.perception.oracle`) says whether the mask is present and, if so, what the
tracker would measure.  After a loss, the pose does *not* come back the instant the mask does:

* a gap of at most ``tracker_bridge_s`` is bridged by the frame-to-frame tracker itself (it resumes
  from its previous pose);
* after a longer gap the pose must be **re-registered** (KARL §IV-B).  KARL seeds the registration
  with the EKF mean, up to ``max_seeded_attempts`` times, then falls back to a cold registration.
  Each attempt succeeds with the probability measured for the rendered pipeline at the seed's
  position and rotation error, for this object, and takes the measured latency
  (:mod:`karl.perception.registration_model`); a failed attempt is followed by the next one;
* EARL (``reacquire = "none"``) has no re-registration: a loss longer than the tracker's bridge is
  never recovered, and the episode ends as a tracking failure (:mod:`karl.task.outcomes`).

State is per env; every random number comes from the episode's own stream (the caller passes
uniform draws), so an episode's losses and recoveries do not depend on the batch it runs in.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

#: (envs (k,) slot indices, seeded (k,) bool, pos_err (k,) m, rot_err (k,) rad, u (k,)) → (success (k,),
#: latency_s (k,)): the attempts of those env slots, each for its slot's object.
RegistrationSampler = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray],
                               tuple[np.ndarray, np.ndarray]]


class Reacquisition:
    """Pose availability of N envs: tracking, bridged gaps and re-registration attempts."""

    def __init__(
        self, n: int, *, mode: str, bridge_s: float, max_seeded: int, sampler: RegistrationSampler | None,
    ) -> None:
        if mode == "reregister" and sampler is None:
            raise ValueError("re-registration needs a registration sampler")
        self.n = n
        self.mode = mode
        self.bridge_s = bridge_s
        self.max_seeded = max_seeded
        self.sampler = sampler
        self.has_pose = np.ones(n, bool)  # a fresh perception pose this step
        self.gap = np.zeros(n)  # s since the mask was lost (while no pose)
        self.pending = np.zeros(n, bool)
        self.pending_left = np.zeros(n)  # s until the pending attempt's result
        self.pending_ok = np.zeros(n, bool)
        self.seeded_failures = np.zeros(n, int)
        #: Re-registration attempts started / succeeded in the running episode.
        self.attempts = np.zeros(n, int)
        self.recoveries = np.zeros(n, int)

    def reset(self, idx: np.ndarray) -> None:
        """Envs ``idx`` start registered (the initial registration, Algorithm 1)."""
        self.has_pose[idx] = True
        self.gap[idx] = 0.0
        self.pending[idx] = False
        self.pending_left[idx] = 0.0
        self.pending_ok[idx] = False
        self.seeded_failures[idx] = 0
        self.attempts[idx] = 0
        self.recoveries[idx] = 0

    def step(
        self, dt: float, mask: np.ndarray, seed_pos_err: np.ndarray, seed_rot_err: np.ndarray, u: np.ndarray
    ) -> np.ndarray:
        """Advance by ``dt`` s given this step's mask presence (N,); returns ``has_pose`` (N,).

        ``seed_pos_err`` (m) and ``seed_rot_err`` (rad) are the errors of the registration seed (the
        EKF mean) against the true pose; ``u`` (N,) uniform draws for the attempts started now.
        """
        tracking = self.has_pose & mask
        self.gap = np.where(tracking, 0.0, np.where(mask, self.gap, self.gap + dt))  # time without a mask
        back = mask & ~self.has_pose
        bridged = back & (self.gap <= self.bridge_s + 1e-9) & ~self.pending
        recovered = bridged
        if self.mode == "reregister":
            start = back & ~bridged & ~self.pending
            if start.any():
                e = np.flatnonzero(start)
                seeded = self.seeded_failures[e] < self.max_seeded
                ok, lat = self.sampler(e, seeded, seed_pos_err[e], seed_rot_err[e], u[e])
                self.pending[e] = True
                self.pending_left[e] = np.asarray(lat, float)
                self.pending_ok[e] = np.asarray(ok, bool)
                self.attempts[e] += 1
            self.pending_left = np.where(self.pending, self.pending_left - dt, self.pending_left)
            done = self.pending & (self.pending_left <= 1e-9)
            success = done & self.pending_ok & mask
            failed = done & ~success
            if failed.any():
                self.seeded_failures[failed] += 1
            self.pending &= ~done
            self.recoveries += success
            self.seeded_failures[success] = 0
            recovered = recovered | success
        self.has_pose = tracking | recovered
        self.gap = np.where(self.has_pose, 0.0, self.gap)
        return self.has_pose
