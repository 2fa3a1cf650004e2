"""Batch scene solver: detections as mixture factors between cameras and objects, solved with
Levenberg–Marquardt (CosyPose's scene refinement, Labbé et al., ECCV 2020, with mixture
factors; ``docs/sceneopt_solver.md``).

Methods: "max-sum" (default, exact mixture NLL), "max" (max-mixture), "hybrid" (exact joint MAP
over each object's detection modes with the cameras fixed, then a joint continuous refinement
with the chosen modes) and "robust-gaussian" (top component + Cauchy: the CosyPose-like
baseline). Backends for max-sum/max: "vectorized" (every factor evaluated in one NumPy pass,
own LM loop on gtsam's linear solver, ``levenberg_marquardt``) or "gtsam" (one gtsam.CustomFactor
per detection and gtsam's LM; the same cost, slower). Fixed and gauge cameras are constants.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from eprogdr.errors import InputError
from eprogdr.geometry import invert_pose, se3_log, se3_right_jacobian_inverse
from sceneopt.graph.estimate_report import (
    DetectionPosteriors,
    DetectionRow,
    NonFiniteTally,
    SceneStructure,
    SolvedPoses,
    SolveTrace,
    build_estimate,
    marginal_covariances,
    nonfinite_notes,
    snapshot,
)
from sceneopt.graph.factors.custom_mixture import mixture_custom_factor
from sceneopt.graph.factors.hybrid import hybrid_object_modes
from sceneopt.graph.factors.robust_gaussian import component_factor, robust_gaussian_factor, top_component
from sceneopt.graph.layout import GraphLayout, aligned_mixture, build_layout, camera_key, object_key
from sceneopt.graph.levenberg_marquardt import (
    LMSettings,
    SchurMarginals,
    bipartite_system,
    levenberg_marquardt,
)
from sceneopt.graph.mixture_terms import MixtureTerms, build_terms, evaluate_terms
from sceneopt.methods import Method, MixtureMethod, check_method
from sceneopt.problem import SceneProblem
from sceneopt.scene import SceneEstimate, SolverStep

BACKENDS = ("vectorized", "gtsam")


@dataclass(frozen=True)
class SceneSolverOptions:
    """backend: "vectorized" or "gtsam" (max-sum/max; robust-gaussian and the hybrid refinement
    always use gtsam's native factors). LM: gtsam's defaults with tight tolerances so noise-free
    problems converge to 1e-9; gtsam_lambda_initial/gtsam_lambda_factor are gtsam's absolute λ·I
    damping (gtsam backend and the hybrid refinement). damping_initial: the vectorized LM's initial λ
    in units of the median diagonal entry of the Gauss–Newton H (Nielsen's gain-ratio update; see
    ``levenberg_marquardt``). cauchy_k: Cauchy width in whitened units (robust-gaussian).
    max_hybrid_modes: largest Π_d K_d per object the exact hybrid solver accepts (its mode
    search is exponential in the detections per object). hybrid_iterations: relinearisations
    of one object's mode search; hybrid_rounds: mode-search/refinement rounds when cameras are
    estimated (cameras are held fixed during each search). compute_covariances: call
    gtsam.Marginals at the solution. record_iterations: keep every LM iterate in the history."""

    backend: str = "vectorized"
    max_iterations: int = 100
    gtsam_lambda_initial: float = 1e-5
    gtsam_lambda_factor: float = 10.0
    relative_tolerance: float = 1e-10
    absolute_tolerance: float = 1e-12
    step_tolerance: float = 1e-10
    damping_initial: float = 1e-2
    cauchy_k: float = 2.0
    max_hybrid_modes: int = 20000
    hybrid_iterations: int = 10
    hybrid_rounds: int = 5
    compute_covariances: bool = True
    record_iterations: bool = True

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise InputError(f"must be one of {BACKENDS}, got {self.backend!r}", field="backend")
        for name in ("max_iterations", "max_hybrid_modes", "hybrid_iterations", "hybrid_rounds"):
            if int(getattr(self, name)) < 1:
                raise InputError(f"must be >= 1, got {getattr(self, name)}", field=name)
        if not (np.isfinite(self.damping_initial) and self.damping_initial > 0):
            raise InputError(f"must be finite and > 0, got {self.damping_initial}", field="damping_initial")
        if not (np.isfinite(self.cauchy_k) and self.cauchy_k > 0):
            raise InputError(f"must be finite and > 0, got {self.cauchy_k}", field="cauchy_k")

    @property
    def lm(self) -> LMSettings:
        return LMSettings(
            max_iterations=self.max_iterations,
            damping_initial=self.damping_initial,
            relative_tolerance=self.relative_tolerance,
            absolute_tolerance=self.absolute_tolerance,
            step_tolerance=self.step_tolerance,
        )


class _State:
    """Variable poses (cameras then objects) and the constants around them."""

    def __init__(self, layout: GraphLayout, objs: dict[int, np.ndarray], cams: dict[int, np.ndarray]):
        self.layout = layout
        self.var_cams = layout.variable_cameras
        self.cam_slot = {v: i for i, v in enumerate(self.var_cams)}
        self.obj_ids = layout.object_indices
        self.obj_slot = {o: i for i, o in enumerate(self.obj_ids)}
        self.keys = [camera_key(v) for v in self.var_cams] + [object_key(o) for o in self.obj_ids]
        self.cams = dict(cams)
        self.objs = dict(objs)

    def stacked(self) -> np.ndarray:
        poses = [self.cams[v] for v in self.var_cams] + [self.objs[o] for o in self.obj_ids]
        return np.stack(poses) if poses else np.zeros((0, 4, 4))

    def unstack(self, X: np.ndarray) -> None:
        nc = len(self.var_cams)
        for i, v in enumerate(self.var_cams):
            self.cams[v] = X[i]
        for i, o in enumerate(self.obj_ids):
            self.objs[o] = X[nc + i]

    def values(self) -> gtsam.Values:
        vals = gtsam.Values()
        for v in self.var_cams:
            vals.insert(camera_key(v), gtsam.Pose3(self.cams[v]))
        for o in self.obj_ids:
            vals.insert(object_key(o), gtsam.Pose3(self.objs[o]))
        return vals

    def from_values(self, vals: gtsam.Values) -> None:
        for v in self.var_cams:
            self.cams[v] = vals.atPose3(camera_key(v)).matrix()
        for o in self.obj_ids:
            self.objs[o] = vals.atPose3(object_key(o)).matrix()

    def step(self, iteration: int, error: float) -> SolverStep:
        return snapshot(iteration, error, self.objs, self.cams)


def _terms(layout: GraphLayout, state: _State) -> MixtureTerms:
    p = layout.problem
    rows = layout.rows
    return build_terms(
        [r.mixture for r in rows],
        [r.detection.view_id for r in rows],
        [r.detection.obj_id for r in rows],
        [state.cam_slot.get(r.detection.view_id, -1) for r in rows],
        [state.obj_slot[r.object_index] for r in rows],
        [
            layout.cam_init[r.detection.view_id] if layout.camera_is_fixed(r.detection.view_id) else None
            for r in rows
        ],
        p.symmetries,
        p.corners,
    )


def _prior_terms(layout: GraphLayout, state: _State, X: np.ndarray, jacobians: bool):
    """Residuals R_p Log(P⁻¹ C) of cameras with a prior covariance: list of (slot, r, J)."""
    out = []
    for v, R in layout.prior_sqrt_info.items():
        if v not in state.cam_slot:
            continue
        i = state.cam_slot[v]
        P = layout.prior_pose[v]
        e = se3_log(invert_pose(P) @ X[i])
        out.append((i, R @ e, R @ se3_right_jacobian_inverse(e) if jacobians else None))
    return out


def _solve_vectorized(
    layout: GraphLayout,
    state: _State,
    method: MixtureMethod,
    options: SceneSolverOptions,
    history: list[SolverStep],
    terms: MixtureTerms,
    tally: NonFiniteTally,
):
    nc = len(state.var_cams)
    n_obj = len(state.obj_ids)

    def error(X: np.ndarray) -> float:
        res = evaluate_terms(terms, X[:nc], X[nc:], method, jacobians=False)
        tally.add(res)
        return float(res.error.sum() + sum(0.5 * r @ r for _, r, _ in _prior_terms(layout, state, X, False)))

    def linearize(X: np.ndarray):
        res = evaluate_terms(terms, X[:nc], X[nc:], method, jacobians=True)
        tally.add(res)
        priors = _prior_terms(layout, state, X, True)
        system = bipartite_system(
            nc,
            n_obj,
            terms.cam_slot,
            terms.obj_slot,
            res.jacobian,
            res.residual,
            [(i, J, r) for i, r, J in priors],
        )
        return float(res.error.sum() + sum(0.5 * r @ r for _, r, _ in priors)), system

    def on_iteration(it: int, X: np.ndarray, err: float) -> None:
        if options.record_iterations:
            state.unstack(X)
            history.append(state.step(it, err))

    result = levenberg_marquardt(state.stacked(), linearize, error, options.lm, on_iteration)
    state.unstack(result.poses)

    def marginals():
        # The Gauss–Newton system at the solution, inverted blockwise by its Schur complement;
        # gtsam.Marginals on the same JacobianFactors when the coupling is stored sparse (large
        # scenes where the dense covariance of the smaller group would not fit).
        X = result.poses
        _, system = linearize(X)
        if isinstance(system.W, np.ndarray):
            return SchurMarginals(system, state.keys)
        res = evaluate_terms(terms, X[:nc], X[nc:], method, jacobians=True)
        keys = state.keys
        unit7, unit6 = gtsam.noiseModel.Unit.Create(7), gtsam.noiseModel.Unit.Create(6)
        graph = gtsam.GaussianFactorGraph()
        J, b = res.jacobian, -res.residual
        for n in range(terms.size):
            okey = keys[nc + terms.obj_slot[n]]
            if terms.cam_slot[n] >= 0:
                graph.push_back(
                    gtsam.JacobianFactor(keys[terms.cam_slot[n]], J[n, :, :6], okey, J[n, :, 6:], b[n], unit7)
                )
            else:
                graph.push_back(gtsam.JacobianFactor(okey, J[n, :, 6:], b[n], unit7))
        for i, r, Jp in _prior_terms(layout, state, X, True):
            graph.push_back(gtsam.JacobianFactor(keys[i], Jp, -r, unit6))
        zero = gtsam.VectorValues()
        for key in keys:
            zero.insert(key, np.zeros(6))
        return gtsam.Marginals(graph, zero)

    return terms, result.error, result.iterations, marginals


def _nonlinear_graph(
    layout: GraphLayout,
    state: _State,
    method: Method,
    options: SceneSolverOptions,
    modes: dict[int, int] | None,
) -> gtsam.NonlinearFactorGraph:
    p = layout.problem
    graph = gtsam.NonlinearFactorGraph()
    for n, row in enumerate(layout.rows):
        v = row.detection.view_id
        okey = object_key(row.object_index)
        fixed = layout.camera_is_fixed(v)
        ckey = None if fixed else camera_key(v)
        T_wc = layout.cam_init[v] if fixed else None
        sym, pts = p.symmetries.get(row.detection.obj_id), p.corners.get(row.detection.obj_id)
        if method in ("max-sum", "max"):
            graph.push_back(mixture_custom_factor(method, row.mixture, okey, ckey, T_wc, sym, pts))
            continue
        # Single-Gaussian factors cannot switch symmetric copies: align once to the initial estimate.
        mix = aligned_mixture(row.mixture, state.cams[v], state.objs[row.object_index], sym, pts)
        if method == "robust-gaussian":
            graph.push_back(robust_gaussian_factor(mix, okey, ckey, T_wc, options.cauchy_k))
        else:
            graph.push_back(component_factor(mix, modes[n], okey, ckey, T_wc))
    for v, R in layout.prior_sqrt_info.items():
        view = next(w for w in p.views if w.view_id == v)
        graph.push_back(
            gtsam.PriorFactorPose3(
                camera_key(v),
                gtsam.Pose3(view.T_world_cam_prior),
                gtsam.noiseModel.Gaussian.Information(R.T @ R),
            )
        )
    return graph


def _solve_gtsam(
    layout: GraphLayout,
    state: _State,
    method: Method,
    options: SceneSolverOptions,
    history: list[SolverStep],
    modes: dict[int, int] | None = None,
    notes: list[str] | None = None,
):
    """gtsam's LM on the native factors; with ``notes``, a linear system gtsam cannot solve ends the
    iterations at the last good iterate with a note (without, it raises)."""
    graph = _nonlinear_graph(layout, state, method, options, modes)
    values = state.values()
    params = gtsam.LevenbergMarquardtParams()
    params.setlambdaInitial(options.gtsam_lambda_initial)
    params.setlambdaFactor(options.gtsam_lambda_factor)
    params.setMaxIterations(options.max_iterations)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    err = optimizer.error()
    it = 0
    for it in range(1, options.max_iterations + 1):
        try:
            optimizer.iterate()
        except RuntimeError as exc:
            # An under-determined system (gtsam's IndeterminateSystem: e.g. RGB-only components
            # whose depth information is numerically zero): the solve stops at the last good
            # iterate and says so, instead of ending the run.
            if notes is None:
                raise
            notes.append(
                f"{method} solve stopped at iteration {it}: gtsam could not solve the linear system "
                f"({str(exc).splitlines()[0] if str(exc) else type(exc).__name__}); the last iterate is kept"
            )
            break
        new = optimizer.error()
        if options.record_iterations:
            state.from_values(optimizer.values())
            history.append(state.step(it, new))
        done = gtsam.checkConvergence(options.relative_tolerance, options.absolute_tolerance, 0.0, err, new)
        err = new
        if done:
            break
    result = optimizer.values()
    state.from_values(result)
    return float(graph.error(result)), it, lambda: gtsam.Marginals(graph, result)


def _hybrid_modes(
    layout: GraphLayout, state: _State, options: SceneSolverOptions, notes: list[str]
) -> dict[int, int]:
    p = layout.problem
    by_object: dict[int, list[int]] = {}
    for n, row in enumerate(layout.rows):
        by_object.setdefault(row.object_index, []).append(n)
    modes: dict[int, int] = {}
    for o, ns in by_object.items():
        label = p.objects[o].obj_id
        sym, pts = p.symmetries.get(label), p.corners.get(label)
        cams = [state.cams[layout.rows[n].detection.view_id] for n in ns]
        mixes = [
            aligned_mixture(layout.rows[n].mixture, c, state.objs[o], sym, pts)
            for n, c in zip(ns, cams, strict=True)
        ]
        try:
            chosen, T = hybrid_object_modes(
                mixes,
                cams,
                state.objs[o],
                f"object {o} (obj_id {label})",
                options.max_hybrid_modes,
                options.hybrid_iterations,
            )
        except RuntimeError as exc:
            # gtsam's IndeterminateSystem (and its other numerical failures) on this object's
            # system: an outcome for this object, not a failure of the scene. Its detections keep
            # their top components and the object its current pose; the support policy then decides
            # per view whether that pose is reported.
            notes.append(
                f"object {o} (obj_id {label}): hybrid mode search failed on an under-determined or "
                f"singular system ({str(exc).splitlines()[0] if str(exc) else type(exc).__name__}); "
                "top components kept"
            )
            chosen, T = tuple(top_component(layout.rows[n].mixture) for n in ns), state.objs[o]
        modes.update(zip(ns, chosen, strict=True))
        state.objs[o] = T
    return modes


def solve_scene(
    problem: SceneProblem, method: Method = "max-sum", options: SceneSolverOptions | None = None
) -> SceneEstimate:
    """Optimize every camera and object of ``problem`` jointly; see the module docstring."""
    opt = options or SceneSolverOptions()
    method = check_method(method)
    layout = build_layout(problem)
    objs = {o: np.asarray(obj.T_world_obj_init, dtype=np.float64) for o, obj in enumerate(problem.objects)}
    state = _State(layout, objs, layout.cam_init)
    history: list[SolverStep] = []
    terms = _terms(layout, state)
    nc = len(state.var_cams)

    def mixture_error() -> float:
        X = state.stacked()
        return float(evaluate_terms(terms, X[:nc], X[nc:], "max-sum", False).error.sum())

    history.append(state.step(0, mixture_error() if layout.rows else 0.0))
    structure = SceneStructure(
        scene_id=problem.scene_id,
        method=method,
        object_ids={o: obj.obj_id for o, obj in enumerate(problem.objects)} if layout.rows else {},
        group_of_view=layout.group_of_view,
        view_groups=layout.view_groups,
        skipped_views=layout.skipped_views,
    )
    fixed = frozenset(v for v in layout.cam_state if layout.camera_is_fixed(v))
    if not layout.rows:
        return build_estimate(
            structure,
            SolvedPoses(objs={}, cams=dict(state.cams), fixed_cams=fixed),
            DetectionPosteriors(),
            SolveTrace(history, 0.0, ["no detection supports an object: nothing to optimize"]),
        )
    selected = None
    tally = NonFiniteTally()
    notes: list[str] = []
    if method in ("max-sum", "max") and opt.backend == "vectorized":
        _, final_error, _, marginals = _solve_vectorized(layout, state, method, opt, history, terms, tally)
    elif method in ("max-sum", "max", "robust-gaussian"):
        final_error, _, marginals = _solve_gtsam(layout, state, method, opt, history, notes=notes)
        if method == "robust-gaussian":
            selected = [top_component(r.mixture) for r in layout.rows]
    else:
        # Mode search with the cameras fixed, then the joint refinement; when the cameras moved,
        # search again at their refined poses until the modes stop changing (block-coordinate
        # descent as in DC-SAM; one round when every camera is fixed).
        modes: dict[int, int] | None = None
        for _ in range(opt.hybrid_rounds if state.var_cams else 1):
            new_modes = _hybrid_modes(layout, state, opt, notes)
            if new_modes == modes:
                break
            modes = new_modes
            if opt.record_iterations:
                history.append(state.step(len(history), mixture_error()))
            final_error, _, marginals = _solve_gtsam(layout, state, method, opt, history, modes, notes)
        selected = [modes[n] for n in range(len(layout.rows))]
    if not opt.record_iterations:
        history.append(state.step(len(history), final_error))
    X = state.stacked()
    post = evaluate_terms(terms, X[:nc], X[nc:], "max-sum", False)
    covs: dict[int, np.ndarray | None] = {}
    if opt.compute_covariances:
        covs, cov_notes = marginal_covariances(marginals, state.keys)
        notes += cov_notes
    else:
        notes.append("covariances not computed (compute_covariances=False)")
    notes += nonfinite_notes(post, [r.detection.index for r in layout.rows], tally)
    cams_out = {v: state.cams[v] for v in layout.cam_state}
    rows = [
        DetectionRow(
            r.detection.index,
            r.detection.view_id,
            r.object_index,
            r.detection.score,
            r.mixture.num_components,
            r.detection.outlier_weight > 0,
        )
        for r in layout.rows
    ]
    return build_estimate(
        structure,
        SolvedPoses(
            objs=state.objs,
            cams=cams_out,
            fixed_cams=fixed,
            obj_covs={o: covs.get(object_key(o)) for o in state.obj_ids},
            cam_covs={v: covs.get(camera_key(v)) for v in state.var_cams},
        ),
        DetectionPosteriors(rows, post, selected),
        SolveTrace(history, final_error, notes),
    )
