"""Checked IK: the MDN proposes, FK verifies, damped least squares refines within the limits.

For each target the solver takes every mode of the mixture (for a pitch-conditioned MDN: at the
pitch the approach constraint asks for, or at a few pitches without one) and, when given, the
arm's current joints as one more start, refines all of them at once with a batched
Levenberg-Marquardt damped-least-squares loop that clamps every step to the joint limits, and
checks each result by forward kinematics. A result counts only when its FK position lies within
``tolerance_m`` of the target (and, with the approach constraint, its tool axis within
``approach_tolerance_rad`` of straight down). If no mode makes it, nearest neighbours from the
training set and random configurations get one more try (and, with the approach constraint, a
lighter axis weight); a target still not reached is reported as not ok, and the service answers
it as ``unreachable`` — never a guess.

Among valid results the one closest to ``near`` wins (so consecutive points of a path never flip
the elbow); without ``near``, the heaviest valid mode (the paper's preference).

Units: metres, radians. Shapes: B targets, S starts per target, n chain joints.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from colonypick.services.ik.kinematics import Kinematics, KinematicsError, cross

log = logging.getLogger(__name__)

#: Targets refined at once; larger batches are solved in chunks of this size.
CHUNK = 2048

#: Pitches a pitch-conditioned MDN is queried at when the request fixes none.
N_PITCHES = 4
#: How far [rad] beyond the training pitches a requested pitch may go before it is clipped.
PITCH_MARGIN = 0.1

#: ``mode`` value of a result that started from the ``near`` joints.
SEED_NEAR = -1
#: ``mode`` value of a result that started from a training-set neighbour or a random draw.
SEED_FALLBACK = -2


@dataclass
class SolveOptions:
    """How to solve.

    Attributes:
        tolerance_m: accept a result only within this distance of the target [m].
        approach: require the tool axis to point along ``approach_direction``.
        approach_tolerance_rad: allowed angle to that direction [rad].
        approach_axis: the tool axis in the tip link's frame (unit 3-vector).
        approach_direction: the wanted direction in the base frame (default straight down).
        near: chain joints (n,) the answer should be closest to (the arm's current joints).
        max_iter: damped-least-squares iterations per pass.
        fallback: try training-set neighbours and random starts when no mode converges.
    """

    tolerance_m: float = 1e-4
    approach: bool = False
    approach_tolerance_rad: float = 0.035
    approach_axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    approach_direction: tuple[float, float, float] = (0.0, 0.0, -1.0)
    near: np.ndarray | None = None
    max_iter: int = 40
    fallback: bool = True


@dataclass
class SolveResult:
    """Per-target results of :meth:`IKSolver.solve` (arrays over B targets).

    Attributes:
        joints: (B, n) chain joints (the best attempt, also where not ok).
        reached: (B, 3) FK of ``joints`` [m].
        error_m: (B,) distance reached-target [m].
        ok: (B,) within tolerance (and approach) and within limits.
        mode: (B,) winning mixture component, or SEED_NEAR / SEED_FALLBACK.
        mode_weight: (B,) mixture weight of that component (0 for other starts).
        raw_joints: (B, n) the MDN's raw prediction, no refinement (the mean of the heaviest
            mode; for a pitch-conditioned MDN see :meth:`IKSolver._propose`).
        raw_error_m: (B,) FK error of the raw prediction [m].
        approach_error_rad: (B,) angle of the tool axis to the wanted direction, or None.
    """

    joints: np.ndarray
    reached: np.ndarray
    error_m: np.ndarray
    ok: np.ndarray
    mode: np.ndarray
    mode_weight: np.ndarray
    raw_joints: np.ndarray
    raw_error_m: np.ndarray
    approach_error_rad: np.ndarray | None = None
    stats: dict[str, Any] = field(default_factory=dict)


class IKSolver:
    """The full solver for one chain.

    Args:
        kin: the chain.
        net: a callable ``(pos (B, 3)[, pitch (B,)]) -> (pi (B, K), mu (B, K, n))`` (a
            :class:`NumpyMDN`), or None to start from random configurations only (no model).
        seeds: optional (joints (M, n), positions (M, 3)) training pairs for the fallback.
        metrics: the model's recorded metrics (for ``ik/info``).
    """

    def __init__(
        self,
        kin: Kinematics,
        net: Any = None,
        seeds: tuple[np.ndarray, np.ndarray] | None = None,
        metrics: dict[str, Any] | None = None,
        rng_seed: int = 0,
    ):
        self.kin = kin
        self.net = net
        self.metrics = metrics or {}
        self._rng = np.random.default_rng(rng_seed)
        self._seed_q: np.ndarray | None = None
        self._seed_p: np.ndarray | None = None
        if seeds is not None:
            self._seed_q = np.asarray(seeds[0], dtype=float)
            self._seed_p = np.asarray(seeds[1], dtype=float)
        span = kin.upper - kin.lower
        self.recipe: dict[str, Any] = {}
        self._max_step = np.minimum(np.where(kin.revolute_mask, 0.6, np.inf), 0.3 * span)

    # ------------------------------------------------------------------------------- loading

    @classmethod
    def load(cls, model_dir: str | Path, urdf: str | Path | None = None) -> IKSolver:
        """Load a model folder written by :func:`colonypick.services.ik.train.train_mdn`.

        ``urdf`` overrides the folder's ``robot.urdf``; its hash must match the model's.
        """
        import torch

        from colonypick.services.ik.mdn import MDN, Normaliser, NumpyMDN
        from colonypick.services.ik.train import CHECKPOINT_FORMAT

        d = Path(model_dir)
        try:
            ckpt = torch.load(d / "model.pt", map_location="cpu", weights_only=True)
        except (OSError, RuntimeError, ValueError) as exc:
            raise KinematicsError(f"cannot load the IK model {d}: {exc}", code="not_ready") from exc
        if ckpt.get("format") != CHECKPOINT_FORMAT:
            raise KinematicsError(f"{d / 'model.pt'} is not a {CHECKPOINT_FORMAT} checkpoint")
        kin = Kinematics.from_file(
            urdf or d / "robot.urdf", ckpt["tip_link"], ckpt.get("base_link")
        )
        if kin.urdf_sha256 != ckpt["urdf_sha256"]:
            raise KinematicsError(
                f"the URDF does not match the model {d} (trained on sha256 "
                f"{ckpt['urdf_sha256'][:12]}, got {kin.urdf_sha256[:12]})"
            )
        model = MDN(**ckpt["model_config"])
        model.load_state_dict(ckpt["state_dict"])
        model.eval()
        net = NumpyMDN(model, Normaliser.from_dict(ckpt["normaliser"]))
        seeds = None
        if (d / "seeds.npz").exists():
            with np.load(d / "seeds.npz", allow_pickle=False) as z:
                seeds = (z["joints"].astype(float), z["positions"].astype(float))
        metrics = dict(ckpt.get("metrics", {}))
        if (d / "eval.json").exists():
            metrics.update(json.loads((d / "eval.json").read_text()))
        solver = cls(kin, net, seeds, metrics)
        solver.recipe = ckpt.get("recipe", {})
        return solver

    # ------------------------------------------------------------------------------- solving

    def solve(self, targets: np.ndarray, options: SolveOptions | None = None) -> SolveResult:
        """Solve many targets at once (vectorised over targets and modes).

        Args:
            targets: (B, 3) or (3,) points in the base frame [m]; NaN/inf is a KinematicsError.
            options: tolerances, approach, near (one (n,) vector shared by all targets).

        Returns:
            a :class:`SolveResult` over the B targets.
        """
        opt = options or SolveOptions()
        t0 = time.perf_counter()
        x = self._check_targets(targets)
        if x.shape[0] > CHUNK:
            # Bounded memory for huge batches (the refinement holds S x n 4x4 frames per target).
            parts = [self.solve(x[i : i + CHUNK], opt) for i in range(0, x.shape[0], CHUNK)]
            out = _concat(parts)
            out.stats["solve_ms"] = (time.perf_counter() - t0) * 1e3
            return out
        near = self._check_near(opt.near)
        b, n = x.shape[0], self.kin.n

        if self.net is not None:
            pi, mu, raw, raw_err = self._propose(x, opt, near)
        else:
            k0 = 8
            pi = np.full((b, k0), 1.0 / k0)
            mu = self.kin.sample(b * k0, self._rng).reshape(b, k0, n)
            raw = mu[np.arange(b), np.argmax(pi, axis=1)]
            raw_err = np.linalg.norm(self.kin.fk(raw) - x, axis=1)
        k = pi.shape[1]

        starts = [mu]
        modes = [np.broadcast_to(np.arange(k), (b, k))]
        weights = [pi]
        if near is not None:
            starts.append(np.broadcast_to(near, (b, 1, n)))
            modes.append(np.full((b, 1), SEED_NEAR))
            weights.append(np.zeros((b, 1)))
        q0 = np.clip(np.concatenate(starts, axis=1), self.kin.lower, self.kin.upper)
        cand = self._refine(x, q0, opt)
        cand_mode = np.concatenate(modes, axis=1)
        cand_w = np.concatenate(weights, axis=1)

        res = self._choose(cand, cand_mode, cand_w, near, opt)
        stats = {"iterations": cand["iterations"], "fallback_targets": 0}
        failed = np.flatnonzero(~res["ok"])
        if opt.fallback and failed.size:
            q_fb = self._fallback_starts(x[failed])
            cand2 = self._refine(x[failed], q_fb, opt, max_iter=max(opt.max_iter, 100))
            m = q_fb.shape[1]
            res2 = self._choose(
                cand2,
                np.full((failed.size, m), SEED_FALLBACK),
                np.zeros((failed.size, m)),
                near,
                opt,
            )
            better = res2["ok"] | (res2["score"] < res["score"][failed])
            for key in res:
                res[key][failed[better]] = res2[key][better]
            stats["fallback_targets"] = int(failed.size)

        failed = np.flatnonzero(~res["ok"])
        if opt.approach and failed.size:
            # The approach residual pulls the tool axis to exactly the wanted direction; where
            # that is impossible (the edge of the down-reachable workspace) the compromise can
            # miss the position while the axis is well within its tolerance. A lighter approach
            # weight from the best attempt trades axis for position; the same checks decide.
            for scale in (0.1, 0.01):
                q_fb = res["q"][failed][:, None, :]
                cand3 = self._refine(x[failed], q_fb, opt, max_iter=100, aw_scale=scale)
                res3 = self._choose(
                    cand3, res["mode"][failed][:, None], res["w"][failed][:, None], near, opt
                )
                for key in res:
                    res[key][failed[res3["ok"]]] = res3[key][res3["ok"]]
                failed = np.flatnonzero(~res["ok"])
                if not failed.size:
                    break

        ok = res["ok"] & self.kin.within_limits(res["q"])
        stats["solve_ms"] = (time.perf_counter() - t0) * 1e3
        return SolveResult(
            joints=res["q"],
            reached=res["p"],
            error_m=res["err"],
            ok=ok,
            mode=res["mode"].astype(int),
            mode_weight=res["w"],
            raw_joints=raw,
            raw_error_m=raw_err,
            approach_error_rad=res["ang"] if opt.approach else None,
            stats=stats,
        )

    def solve_path(self, targets: np.ndarray, options: SolveOptions | None = None) -> SolveResult:
        """Solve targets in order, each with ``near`` = the previous answer (smooth paths).

        The first target uses ``options.near`` when given. Shapes as :meth:`solve`.
        """
        opt = options or SolveOptions()
        x = self._check_targets(targets)
        parts = []
        near = opt.near
        for i in range(x.shape[0]):
            r = self.solve(x[i : i + 1], _replace(opt, near=near))
            parts.append(r)
            if r.ok[0]:
                near = r.joints[0]
        return _concat(parts)

    # ------------------------------------------------------------------------------ internals

    @property
    def conditioned(self) -> bool:
        """True when the MDN takes the tool pitch as a fourth input (``condition="pitch"``)."""
        return bool(getattr(self.net, "conditioned", False))

    @property
    def pitch_axis(self) -> np.ndarray:
        """The tool axis (tip frame) whose angle from straight down the MDN was trained on."""
        return np.asarray(self.recipe.get("pitch_axis", (0.0, 0.0, 1.0)), dtype=float)

    @property
    def pitch_grid(self) -> np.ndarray:
        """Pitches [rad] (P,) queried when the request fixes none: quantiles of the data's."""
        if not hasattr(self, "_pitch_grid"):
            q = self._seed_q if self._seed_q is not None else self.kin.sample(4096, self._rng)
            pitch = self.kin.tool_pitch(q, self.pitch_axis, (0.0, 0.0, -1.0))
            self._pitch_grid = np.quantile(pitch, (np.arange(N_PITCHES) + 0.5) / N_PITCHES)
            self._pitch_range = (float(pitch.min()), float(pitch.max()))
        return self._pitch_grid

    @property
    def pitch_range(self) -> tuple[float, float]:
        """Smallest and largest pitch [rad] of the training pairs the solver holds."""
        self.pitch_grid  # noqa: B018 (computes both)
        return self._pitch_range

    def requested_pitch(self, opt: SolveOptions) -> float | None:
        """The pitch [rad] an approach constraint asks for, or None (no usable constraint)."""
        if not opt.approach or not np.allclose(opt.approach_axis, self.pitch_axis):
            return None
        d = np.asarray(opt.approach_direction, dtype=float)
        want = float(np.arccos(np.clip(-d[2] / np.linalg.norm(d), -1.0, 1.0)))
        # Never ask the network far outside what it saw (an arm whose tool cannot point that
        # way): the nearest pitch it knows still gives in-distribution starts; checks decide.
        lo, hi = self.pitch_range
        return float(np.clip(want, lo - PITCH_MARGIN, hi + PITCH_MARGIN))

    def _propose(
        self, x: np.ndarray, opt: SolveOptions, near: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The MDN's modes as starts, and its raw answer (no refinement).

        Returns pi (B, K') weights, mu (B, K', n) means, raw (B, n), raw_err (B,) [m]. A
        position-only MDN (the paper): its K modes, raw = the heaviest mode's mean. A
        pitch-conditioned MDN: with an approach constraint, the K modes at the requested pitch
        (raw = the heaviest); otherwise the modes at each pitch of :attr:`pitch_grid` (plus the
        pitch of ``near``), K' = K x P, weights divided by P, and raw = the heaviest mode at
        ``near``'s pitch, or without ``near`` the heaviest mode of the pitch whose mean lands
        closest (one FK per pitch, no iteration).
        """
        b = x.shape[0]
        rows = np.arange(b)
        if not self.conditioned:
            pi, mu = self.net(x)
            raw = mu[rows, np.argmax(pi, axis=1)]
            return pi, mu, raw, np.linalg.norm(self.kin.fk(raw) - x, axis=1)
        want = self.requested_pitch(opt)
        if want is not None:
            pi, mu = self.net(x, want)
            raw = mu[rows, np.argmax(pi, axis=1)]
            return pi, mu, raw, np.linalg.norm(self.kin.fk(raw) - x, axis=1)
        pitches = list(self.pitch_grid)
        if near is not None:
            pitches.append(float(self.kin.tool_pitch(near[None], self.pitch_axis)[0]))
        p = len(pitches)
        # One network pass over all (target, pitch) pairs: (P*B, 4) inputs.
        pi_all, mu_all = self.net(np.tile(x, (p, 1)), np.repeat(pitches, b))
        k, n = pi_all.shape[1], mu_all.shape[2]
        pi_all = pi_all.reshape(p, b, k)
        mu_all = mu_all.reshape(p, b, k, n)
        heavy = np.argmax(pi_all, axis=2)  # (P, B)
        cand = mu_all[np.arange(p)[:, None], rows[None, :], heavy]  # (P, B, n)
        cand_err = np.linalg.norm(self.kin.fk(cand) - x[None], axis=2)  # (P, B)
        pick = np.full(b, p - 1) if near is not None else np.argmin(cand_err, axis=0)
        raw = cand[pick, rows]
        raw_err = cand_err[pick, rows]
        pi = pi_all.transpose(1, 0, 2).reshape(b, p * k) / p
        mu = mu_all.transpose(1, 0, 2, 3).reshape(b, p * k, n)
        return pi, mu, raw, raw_err

    def _check_targets(self, targets: Any) -> np.ndarray:
        try:
            x = np.asarray(targets, dtype=float)
        except (TypeError, ValueError) as exc:
            raise KinematicsError(f"targets must be numbers: {exc}") from exc
        x = np.atleast_2d(x)
        if x.ndim != 2 or x.shape[1] != 3 or x.shape[0] == 0:
            raise KinematicsError(f"targets must have shape (B, 3), got {np.shape(targets)}")
        if not np.all(np.isfinite(x)):
            bad = np.flatnonzero(~np.all(np.isfinite(x), axis=1)).tolist()
            raise KinematicsError(
                "targets must be finite (no NaN or infinity)", details={"indices": bad}
            )
        return x

    def _check_near(self, near: Any) -> np.ndarray | None:
        if near is None:
            return None
        q = np.asarray(near, dtype=float).reshape(-1)
        if q.shape[0] != self.kin.n or not np.all(np.isfinite(q)):
            raise KinematicsError(
                f"near must be {self.kin.n} finite joints {self.kin.chain_names}"
            )
        return np.clip(q, self.kin.lower, self.kin.upper)

    def _fallback_starts(self, x: np.ndarray, n_nn: int = 12, n_rand: int = 12) -> np.ndarray:
        b = x.shape[0]
        parts = []
        if self._seed_q is not None and self._seed_p is not None:
            # Brute force: only targets no mode reached get here, against a few thousand pairs.
            kk = min(n_nn, self._seed_q.shape[0])
            d2 = ((x[:, None, :] - self._seed_p[None, :, :]) ** 2).sum(axis=2)
            idx = np.argpartition(d2, kk - 1, axis=1)[:, :kk]
            parts.append(self._seed_q[idx])
        parts.append(self.kin.sample(b * n_rand, self._rng).reshape(b, n_rand, self.kin.n))
        return np.concatenate(parts, axis=1)

    def _residual(
        self, x: np.ndarray, q: np.ndarray, opt: SolveOptions, aw_scale: float = 1.0
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Residual r (M, m), Jacobian (M, m, n), tip p (M, 3), position and angle errors (M,)."""
        p, rot, jp, jw = self.kin.fk_jacobian(q)
        assert jp is not None and jw is not None
        r = x - p
        err = np.linalg.norm(r, axis=1)
        if not opt.approach:
            return r, jp, p, err, np.zeros(len(p))
        a = rot @ np.asarray(opt.approach_axis, dtype=float)
        d = np.asarray(opt.approach_direction, dtype=float)
        ang = np.arccos(np.clip(a @ d, -1.0, 1.0))
        w = self._approach_weight * aw_scale
        ja = cross(jw.transpose(0, 2, 1), a[:, None, :]).transpose(0, 2, 1)
        return (
            np.concatenate([r, w * (d - a)], axis=1),
            np.concatenate([jp, w * ja], axis=1),
            p,
            err,
            ang,
        )

    @property
    def _approach_weight(self) -> float:
        # Metres of position residual worth one radian of tool-axis error: a tenth of the reach.
        if not hasattr(self, "_aw"):
            tips = self.kin.fk(self.kin.sample(256, self._rng))
            reach = float(np.max(np.linalg.norm(tips, axis=1)))
            self._aw = max(0.1 * reach, 1e-3)
        return self._aw

    def _refine(
        self,
        x: np.ndarray,
        q0: np.ndarray,
        opt: SolveOptions,
        max_iter: int | None = None,
        aw_scale: float = 1.0,
    ) -> dict[str, Any]:
        """Levenberg-Marquardt DLS from starts ``q0`` (B, S, n) towards targets ``x`` (B, 3)."""
        b, s, n = q0.shape
        xs = np.repeat(x, s, axis=0)
        q = q0.reshape(b * s, n).copy()
        conv_pos = min(1e-6, 0.01 * opt.tolerance_m)
        conv_ang = 0.25 * opt.approach_tolerance_rad
        r, jac, p, err, ang = self._residual(xs, q, opt, aw_scale)
        cost = np.einsum("ij,ij->i", r, r)
        lam = np.full(b * s, 1e-3)
        active = np.arange(b * s)
        its = 0
        for _ in range(max_iter or opt.max_iter):
            conv = (err <= conv_pos) & (ang <= conv_ang)
            # A target is done once one of its starts converged; with `near`, once the start
            # from `near` (the last one) converged or every start did.
            conv_t = conv.reshape(b, s)
            done_t = conv_t.any(axis=1)
            if opt.near is not None:
                done_t = conv_t[:, -1] | conv_t.all(axis=1)
            act_rows = ~np.repeat(done_t, s) & ~conv
            active = np.flatnonzero(act_rows)
            if active.size == 0:
                break
            its += 1
            ja = jac[active]
            qa = q[active]
            dq = self._dls_step(ja, r[active], lam[active])
            # Active set: a joint at a limit that the step pushes further out is frozen and the
            # step re-solved without it (plain clamping stalls next to a limit).
            blocked = ((qa <= self.kin.lower) & (dq < 0)) | ((qa >= self.kin.upper) & (dq > 0))
            rows = np.flatnonzero(blocked.any(axis=1))
            if rows.size:
                free = ~blocked[rows]
                dq[rows] = self._dls_step(
                    ja[rows] * free[:, None, :], r[active][rows], lam[active][rows]
                ) * free
            scale = np.max(np.abs(dq) / self._max_step, axis=1)
            dq = dq / np.maximum(scale, 1.0)[:, None]
            q_new = np.clip(qa + dq, self.kin.lower, self.kin.upper)
            r2, j2, p2, e2, a2 = self._residual(xs[active], q_new, opt, aw_scale)
            c2 = np.einsum("ij,ij->i", r2, r2)
            better = c2 < cost[active]
            idx = active[better]
            q[idx], r[idx], jac[idx], p[idx], err[idx], ang[idx], cost[idx] = (
                q_new[better], r2[better], j2[better], p2[better], e2[better], a2[better],
                c2[better],
            )
            lam[idx] = np.maximum(lam[idx] * 0.3, 1e-6)
            worse = active[~better]
            lam[worse] = np.minimum(lam[worse] * 5.0, 1e2)
        return {
            "q": q.reshape(b, s, n),
            "p": p.reshape(b, s, 3),
            "err": err.reshape(b, s),
            "ang": ang.reshape(b, s),
            "iterations": its,
        }

    @staticmethod
    def _dls_step(jac: np.ndarray, r: np.ndarray, lam: np.ndarray) -> np.ndarray:
        """Damped least squares dq = J^T (J J^T + lam^2 I)^-1 r; J (M, m, n), r (M, m) -> (M, n)."""
        jt = jac.transpose(0, 2, 1)
        a_mat = jac @ jt + (lam**2)[:, None, None] * np.eye(jac.shape[1])
        return (jt @ np.linalg.solve(a_mat, r[..., None]))[..., 0]

    def _choose(
        self,
        cand: dict[str, Any],
        modes: np.ndarray,
        weights: np.ndarray,
        near: np.ndarray | None,
        opt: SolveOptions,
    ) -> dict[str, np.ndarray]:
        err, ang = cand["err"], cand["ang"]
        valid = err <= opt.tolerance_m
        if opt.approach:
            valid &= ang <= opt.approach_tolerance_rad
        if near is not None:
            span = self.kin.upper - self.kin.lower
            pref = np.linalg.norm((cand["q"] - near) / span, axis=2)
        else:
            pref = -weights
        # Converged answers first, then merely valid ones (each by preference), then the rest by
        # their error: a valid start that stopped early must not beat a converged one.
        conv = valid & (err <= min(1e-6, 0.01 * opt.tolerance_m))
        score = np.where(
            conv, pref - 2e6, np.where(valid, pref - 1e6, err + (ang if opt.approach else 0.0))
        )
        best = np.argmin(score, axis=1)
        rows = np.arange(err.shape[0])
        return {
            "q": cand["q"][rows, best],
            "p": cand["p"][rows, best],
            "err": err[rows, best],
            "ang": ang[rows, best],
            "ok": valid[rows, best],
            "mode": modes[rows, best].astype(float),
            "w": weights[rows, best],
            "score": np.where(valid[rows, best], -np.inf, score[rows, best]),
        }


def _replace(opt: SolveOptions, **kw: Any) -> SolveOptions:
    from dataclasses import replace

    return replace(opt, **kw)


def _concat(parts: list[SolveResult]) -> SolveResult:
    def cat(name: str) -> Any:
        vals = [getattr(p, name) for p in parts]
        return None if vals[0] is None else np.concatenate(vals)

    return SolveResult(
        joints=cat("joints"),
        reached=cat("reached"),
        error_m=cat("error_m"),
        ok=cat("ok"),
        mode=cat("mode"),
        mode_weight=cat("mode_weight"),
        raw_joints=cat("raw_joints"),
        raw_error_m=cat("raw_error_m"),
        approach_error_rad=cat("approach_error_rad"),
        stats={"solve_ms": sum(p.stats.get("solve_ms", 0.0) for p in parts)},
    )
