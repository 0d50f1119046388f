"""The joint registration energy and its Levenberg-Marquardt solver.

Variables live on manifolds and are updated through a local parameter vector; residual blocks
are functions of the variables. A block's Jacobian is its own closed form where it has one
(``jacobian``: the keypoint and object terms, through each variable's derivative at the update
0), else central differences of its residuals, so a new block is a new class, not a new solver.

NumPy, not torch: the problems are small (a 6-DoF camera, 9 unknowns per matched object) and a
solve is thousands of small array operations, where torch's per-operation overhead was most of
the time (15.5 -> 3.9 ms a pair problem over 116 that runs solved, the same iterations and
rejections; benchmarks/pair_solve.py, BENCHMARKS.md session 33), and a run with SIFT features
imports no torch at all.

Frame i is the identity; the camera variable ``"camera"`` is T_ij, mapping frame-j points into i.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

DTYPE = np.float64
# The step of the central differences for a block without a closed-form Jacobian (radians,
# metres, scale units): rounding costs about eps / h, truncation h^2 times the third derivative.
# On the Jacobian test's blocks they came within 3e-11 of the closed forms (entries up to 0.13).
DIFFERENCE_STEP = 1e-6


def _skew(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rodrigues' formula, with its series near zero (the Jacobians are taken at the identity)."""
    theta2 = float(w @ w)
    K = _skew(w)
    if theta2 < 1e-12:
        a, b = 1.0 - theta2 / 6.0, 0.5 - theta2 / 24.0
    else:
        theta = np.sqrt(theta2)
        a, b = np.sin(theta) / theta, (1.0 - np.cos(theta)) / (theta * theta)
    return np.eye(3) + a * K + b * (K @ K)


def _axis_matrix(axis: int, c: float, s: float, one: float) -> np.ndarray:
    """The rotation about x, y or z (axis 0, 1, 2) written in (c, s, one): (cos, sin, 1) gives the
    rotation, (-sin, cos, 0) its derivative by the angle."""
    if axis == 0:
        entries = (one, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)
    elif axis == 1:
        entries = (c, 0.0, s, 0.0, one, 0.0, -s, 0.0, c)
    else:
        entries = (c, -s, 0.0, s, c, 0.0, 0.0, 0.0, one)
    return np.array(entries).reshape(3, 3)


def _axis_rotations(angles: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """[(R_axis, dR_axis / d angle)] for x, y, z: the factors of euler_xyz and their derivatives."""
    out = []
    for axis in range(3):
        c, s = np.cos(angles[axis]), np.sin(angles[axis])
        out.append((_axis_matrix(axis, c, s, 1.0), _axis_matrix(axis, -s, c, 0.0)))
    return out


def euler_xyz(angles: np.ndarray) -> np.ndarray:
    """R = Rx(a) Ry(b) Rz(c), the ObjectMatch parametrization."""
    Rx, Ry, Rz = (_axis_matrix(k, np.cos(angles[k]), np.sin(angles[k]), 1.0) for k in range(3))
    return Rx @ Ry @ Rz


def _rotation_jacobian(R: np.ndarray, angles: np.ndarray, rotation: str) -> np.ndarray:
    """[3 x 3 x 3] dR / d(rotation update) at the update 0: the pose's R for ``lie``
    (R <- exp(w) R), R = euler_xyz(angles) for ``euler``."""
    if rotation == "lie":
        basis = np.eye(3)
        return np.stack([_skew(basis[k]) @ R for k in range(3)], axis=-1)
    (Rx, dRx), (Ry, dRy), (Rz, dRz) = _axis_rotations(angles)
    return np.stack([dRx @ Ry @ Rz, Rx @ dRy @ Rz, Rx @ Ry @ dRz], axis=-1)


def _through(points: np.ndarray, dR: np.ndarray) -> np.ndarray:
    """[N x 3 x k]: sum_b dR[a, b, k] points[n, b], each point through a matrix derivative; one
    matrix product (np.einsum's loop was 10 times as slow on 300 points)."""
    k = dR.shape[-1]
    return (points @ dR.transpose(1, 0, 2).reshape(3, 3 * k)).reshape(-1, 3, k)


def matrix_to_euler_xyz(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    # Intrinsic XYZ: R = Rx Ry Rz.
    return Rotation.from_matrix(R).as_euler("XYZ")


class PoseVariable:
    """A rigid pose (R, t). ``rotation='lie'``: R <- exp(d) R; ``'euler'``: angles <- angles + d."""

    dim = 6

    def __init__(self, T: np.ndarray, rotation: str = "lie"):
        if rotation not in ("lie", "euler"):
            raise ValueError("rotation must be 'lie' or 'euler'")
        self.rotation = rotation
        self.R = np.array(T[:3, :3], dtype=DTYPE)
        self.t = np.array(T[:3, 3], dtype=DTYPE)
        self.angles = np.array(matrix_to_euler_xyz(T[:3, :3]), dtype=DTYPE)

    def at(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(R, t) after the local update ``d`` [6] = [rotation 3, translation 3]."""
        if self.rotation == "lie":
            return so3_exp(d[:3]) @ self.R, self.t + d[3:]
        return euler_xyz(self.angles + d[:3]), self.t + d[3:]

    def jacobian(self) -> tuple[np.ndarray, np.ndarray]:
        """(dR [3 x 3 x 6], dt [3 x 6]): how ``at(d)`` changes with d at d = 0."""
        dR = np.zeros((3, 3, self.dim))
        dR[:, :, :3] = _rotation_jacobian(self.R, self.angles, self.rotation)
        dt = np.zeros((3, self.dim))
        dt[:, 3:] = np.eye(3)
        return dR, dt

    def update(self, d: np.ndarray) -> None:
        step = np.asarray(d, dtype=DTYPE)
        if self.rotation == "lie":
            self.R, self.t = self.at(step)
        else:
            self.angles = self.angles + step[:3]
            self.R, self.t = euler_xyz(self.angles), self.t + step[3:]

    def state(self):
        return (self.R.copy(), self.t.copy(), self.angles.copy())

    def restore(self, s) -> None:
        self.R, self.t, self.angles = (v.copy() for v in s)

    @property
    def matrix(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.t
        return T


class ObjectVariable:
    """A 9-DoF object pose in frame i: rotation (as PoseVariable), translation and three scales."""

    dim = 9

    def __init__(self, T: np.ndarray, scale: np.ndarray, rotation: str = "lie"):
        self.pose = PoseVariable(T, rotation)
        self.s = np.array(scale, dtype=DTYPE)

    def at(self, d: np.ndarray):
        R, t = self.pose.at(d[:6])
        return R, t, self.s + d[6:]

    def jacobian(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(dR [3 x 3 x 9], dt [3 x 9], ds [3 x 9]): how ``at(d)`` changes with d at d = 0."""
        dR6, dt6 = self.pose.jacobian()
        dR = np.zeros((3, 3, self.dim))
        dt = np.zeros((3, self.dim))
        ds = np.zeros((3, self.dim))
        dR[:, :, :6], dt[:, :6] = dR6, dt6
        ds[:, 6:] = np.eye(3)
        return dR, dt, ds

    def update(self, d) -> None:
        d = np.asarray(d, dtype=DTYPE)
        self.pose.update(d[:6])
        self.s = self.s + d[6:]

    def state(self):
        return (self.pose.state(), self.s.copy())

    def restore(self, st) -> None:
        self.pose.restore(st[0])
        self.s = st[1].copy()

    @property
    def matrix(self) -> np.ndarray:
        return self.pose.matrix

    @property
    def scale(self) -> np.ndarray:
        return self.s.copy()


class ObjectBlock:
    """ObjectMatch's E_o for one object matched in frames i and j.

    Residual per NOC point: c_w (R_o (|s_o| * x_noc) + t_o - p), with p the back-projected depth
    point in frame i (identity) or R_c d_j + t_c for frame j, c_w = 1 / sqrt(points in that frame),
    times the object residual weight (0.01 in the paper). noc_*, d_*: [K x 3]. ``reject_floor``
    (m): the shared rejection schedule never cuts these residuals below it.
    """

    def __init__(
        self,
        noc_i,
        d_i,
        noc_j,
        d_j,
        variable: str,
        weight: float = 0.01,
        camera: str = "camera",
        reject_floor: float = 0.0,
    ):
        self.name = variable
        self.reject_floor = reject_floor
        self.x = np.concatenate([noc_i, noc_j]).astype(DTYPE)
        self.d = np.concatenate([d_i, d_j]).astype(DTYPE)
        self.in_j = np.zeros(len(self.x), dtype=bool)
        self.in_j[len(noc_i) :] = True
        self.active = np.ones(len(self.x), dtype=bool)
        self.weight, self.variable, self.camera = weight, variable, camera

    def _diff(self, values: dict) -> np.ndarray:
        R_o, t_o, s_o = values[self.variable]
        R_c, t_c = values[self.camera]
        model = (self.x * np.abs(s_o)) @ R_o.T + t_o
        target = np.where(self.in_j[:, None], self.d @ R_c.T + t_c, self.d)
        return model - target

    def _coefficients(self) -> np.ndarray:
        """[K x 1] weight x c_w of every point."""
        n_i = max(int((self.active & ~self.in_j).sum()), 1)
        n_j = max(int((self.active & self.in_j).sum()), 1)
        return self.weight * np.where(self.in_j, 1.0 / np.sqrt(n_j), 1.0 / np.sqrt(n_i))[:, None]

    def residuals(self, values: dict) -> np.ndarray:
        return (self._coefficients() * self._diff(values))[self.active].reshape(-1)

    def jacobian(self, values: dict, derivatives: dict, slices: dict, n: int) -> np.ndarray:
        """[rows of ``residuals`` x n] at the update 0; ``derivatives``: each variable's ``jacobian()``."""
        R_o, _, s_o = values[self.variable]
        dR_o, dt_o, ds_o = derivatives[self.variable]
        dR_c, dt_c = derivatives[self.camera]
        act = self.active
        x, d, in_j = self.x[act], self.d[act], self.in_j[act]
        c = self._coefficients()[act][:, :, None]
        # model_a = sum_b R_o[a, b] |s_b| x_b + t_o[a]; target = R_c d + t_c for frame j's points.
        d_model = _through(x * np.abs(s_o), dR_o) + dt_o + _through(x * np.sign(s_o), R_o[:, :, None] * ds_o[None])
        d_target = (_through(d, dR_c) + dt_c) * in_j[:, None, None]
        J = np.zeros((3 * len(x), n))
        J[:, slices[self.variable]] = (c * d_model).reshape(-1, d_model.shape[-1])
        J[:, slices[self.camera]] -= (c * d_target).reshape(-1, d_target.shape[-1])
        return J

    def errors(self, values: dict) -> np.ndarray:
        return np.linalg.norm(self._diff(values), axis=1)

    @property
    def n_active(self) -> int:
        return int(self.active.sum())


class KeypointBlock:
    """Residual w (R p_j + t - p_i) per kept match, w = 1 / N (ObjectMatch's E_c).

    p_i, p_j: [N x 3] matched points in frames i and j.
    """

    name = "keypoints"
    reject_floor = 0.0  # the shared rejection schedule applies in full (ObjectBlock's may be raised)

    def __init__(self, p_i: np.ndarray, p_j: np.ndarray, weight: float = 1.0, camera: str = "camera"):
        self.p_i = np.array(p_i, dtype=DTYPE)
        self.p_j = np.array(p_j, dtype=DTYPE)
        self.active = np.ones(len(p_i), dtype=bool)
        self.weight = weight
        self.camera = camera

    def _diff(self, values: dict) -> np.ndarray:
        R, t = values[self.camera]
        return self.p_j @ R.T + t - self.p_i

    def residuals(self, values: dict) -> np.ndarray:
        n = max(int(self.active.sum()), 1)
        diff = self._diff(values)[self.active]
        return (self.weight / n) * diff.reshape(-1)

    def jacobian(self, values: dict, derivatives: dict, slices: dict, n: int) -> np.ndarray:
        """[rows of ``residuals`` x n] at the update 0; ``derivatives``: each variable's ``jacobian()``."""
        dR, dt = derivatives[self.camera]
        p = self.p_j[self.active]
        w = self.weight / max(len(p), 1)
        J = np.zeros((3 * len(p), n))
        J[:, slices[self.camera]] = w * (_through(p, dR) + dt).reshape(-1, dR.shape[-1])
        return J

    def errors(self, values: dict) -> np.ndarray:
        """[N] metric error of every correspondence (also inactive ones)."""
        return np.linalg.norm(self._diff(values), axis=1)

    @property
    def n_active(self) -> int:
        return int(self.active.sum())


@dataclass
class SolveReport:
    iterations: int
    initial_cost: float
    final_cost: float
    rejected: dict = field(default_factory=dict)
    converged: bool = False


class Problem:
    """Variables and residual blocks; ``solve`` runs LM with Marquardt damping."""

    def __init__(self):
        self.variables: dict[str, PoseVariable | ObjectVariable] = {}
        self.blocks: list = []

    def add_variable(self, name: str, var) -> None:
        self.variables[name] = var

    def add_block(self, block) -> None:
        self.blocks.append(block)

    def _slices(self):
        out, k = {}, 0
        for name, v in self.variables.items():
            out[name] = slice(k, k + v.dim)
            k += v.dim
        return out, k

    def _values(self, d: np.ndarray, slices) -> dict:
        return {name: v.at(d[slices[name]]) for name, v in self.variables.items()}

    def residual_vector(self, d: np.ndarray, slices) -> np.ndarray:
        values = self._values(d, slices)
        parts = [b.residuals(values) for b in self.blocks]
        return np.concatenate(parts) if parts else np.zeros(0)

    def cost(self) -> float:
        slices, n = self._slices()
        r = self.residual_vector(np.zeros(n), slices)
        return float((r * r).sum())

    def _differences(self, block, slices, n: int) -> np.ndarray:
        """[rows x n] central differences of ``block.residuals`` at the update 0."""
        columns = []
        for k in range(n):
            step = np.zeros(n)
            step[k] = DIFFERENCE_STEP
            plus = block.residuals(self._values(step, slices))
            minus = block.residuals(self._values(-step, slices))
            columns.append((plus - minus) / (2 * DIFFERENCE_STEP))
        return np.stack(columns, axis=1)

    def jacobian(self, slices, n: int) -> np.ndarray:
        """[residuals x n] d residual_vector / d update at the update 0: each block's closed form
        where it has one, central differences for the others."""
        values = self._values(np.zeros(n), slices)
        derivatives = {name: v.jacobian() for name, v in self.variables.items()}
        parts = []
        for b in self.blocks:
            if hasattr(b, "jacobian"):
                parts.append(b.jacobian(values, derivatives, slices, n))
            else:
                parts.append(self._differences(b, slices, n))
        return np.concatenate(parts) if parts else np.zeros((0, n))

    def current_values(self) -> dict:
        slices, n = self._slices()
        return self._values(np.zeros(n), slices)

    def solve(self, iterations: int = 30, lambda0: float = 1e-5, tol: float = 1e-12) -> SolveReport:
        slices, n = self._slices()
        zero = np.zeros(n)
        lam = lambda0
        r = self.residual_vector(zero, slices)
        cost0 = cost = float((r * r).sum())
        converged = False
        it = 0
        for it in range(1, iterations + 1):  # noqa: B007 (it is reported after the loop)
            J = self.jacobian(slices, n)
            JtJ = J.T @ J
            g = J.T @ r
            A = JtJ + lam * np.diag(np.clip(np.diagonal(JtJ), 1e-12, None))
            try:
                step = -np.linalg.solve(A, g)
            except np.linalg.LinAlgError:
                break
            saved = {k: v.state() for k, v in self.variables.items()}
            for name, v in self.variables.items():
                v.update(step[slices[name]])
            r_new = self.residual_vector(zero, slices)
            cost_new = float((r_new * r_new).sum())
            if cost_new <= cost:
                gain = cost - cost_new
                r, cost, lam = r_new, cost_new, max(lam / 10.0, 1e-12)
                if gain <= tol * max(cost, 1e-30) or float(np.abs(step).max()) < 1e-10:
                    converged = True
                    break
            else:
                for k, v in self.variables.items():
                    v.restore(saved[k])
                # At the minimum a step only changes the cost by rounding: that is convergence,
                # not a reason to keep raising lambda.
                if cost_new - cost <= 1e-9 * max(cost, 1e-30) or lam > 1e8:
                    converged = True
                    break
                lam *= 10.0
        return SolveReport(it, cost0, cost, converged=converged)

    def solve_robust(
        self,
        reject_schedule=(0.15,),
        rounds: int = 3,
        min_active: int = 5,
        tighter: dict | None = None,
        tighter_min_active: int = 5,
        **kw,
    ) -> SolveReport:
        """Solve, then for each distance of ``reject_schedule`` (metres, decreasing) deactivate the
        correspondences whose error exceeds it and re-solve; then the same for the distances
        ``tighter`` names for some blocks only (block name -> distances), the others unchanged,
        where a step leaves at least ``tighter_min_active`` correspondences in the block.

        A schedule, not one distance: admitting matches at 30 cm and keeping all under 15 cm (the
        paper) left TUM fr3/cabinet pairs 14 cm off on average; tightening in steps to 5 cm brought them
        to 3.5 cm (BENCHMARKS.md). Errors are recomputed from all correspondences every round, so a
        match dropped early returns once the estimate improves; a distance that would leave fewer than
        ``min_active`` correspondences in a block is not applied to it.
        """
        report = self.solve(**kw)
        steps = [(d, None) for d in reject_schedule]
        steps += [(d, name) for name, distances in (tighter or {}).items() for d in distances]
        for distance, only in steps:
            for _ in range(rounds):
                values = self.current_values()
                keeps = [
                    b.errors(values) <= max(distance, b.reject_floor) if only in (None, b.name) else b.active.copy()
                    for b in self.blocks
                ]
                # A block with too few consistent correspondences left (a wrong object match) is
                # dropped whole, as long as another block still constrains the problem; a tightening
                # step only for some blocks is not applied to a block it would leave too few.
                viable = [int(k.sum()) >= (min_active if only is None else tighter_min_active) for k in keeps]
                changed = False
                for b, keep, ok in zip(self.blocks, keeps, viable):
                    if not ok:
                        others = any(v for v, other in zip(viable, self.blocks) if other is not b)
                        if only is None and others and b.n_active:
                            keep = np.zeros_like(keep)
                        else:
                            continue
                    if not np.array_equal(keep, b.active):
                        b.active = keep
                        changed = True
                if not changed:
                    break
                report = self.solve(**kw)
        report.rejected = {b.name: int((~b.active).sum()) for b in self.blocks}
        return report
