"""The `gacgn` backend: grasp candidates from the trained GACGN network.

The network works in a camera frame. The planner's Scene gives the camera's position only; the
network was trained with random rolls about the optical axis, so any roll serves: the frame used
here looks from the camera at the cloud's centroid. Of the num_contacts prediction points,
`target_contacts` are farthest-point samples of the target (the network's first level is local,
so where its centres lie does not change what it sees) and the rest cover the scene.

Widths. A network with width bins gives each grasp a distribution over the width it needs; the
backend asks it the gripper's question: the probability p_fit that the width lies in the gripper's
range [min_width, max_width - width_margin]. Where p_fit >= fit_threshold the candidate's width is
the median of the distribution within that range, and its score is multiplied by p_fit (grasps
that surely fit rank first); elsewhere the width is the unrestricted median, which the planner's
width filter then drops unless it fits anyway. A network with one regressed width gives that.

Baselines. A predicted baseline within snap_angle (30 deg) of the observed inward surface normal at
its contact takes that normal, the approach made orthogonal again (snap_to_surface): the network's
baselines scatter about their labels' (median 19 deg on the test set), and an antipodal grasp closes
along the normal up to its friction cone (docs/decisions.md has what it did in the benchmark).

Scores. The network's confidence times the approach bin's probability times p_fit, times
view_factor: approaches from the camera's side (through observed space) rank up to twice as high
as those facing away from it, as the geometric backend ranks its grasps (docs/decisions.md).
"""

from __future__ import annotations

import pathlib
from dataclasses import dataclass, field

import numpy as np
import torch
from scipy.special import softmax
from torch.nn import functional as F

from gacgn.core.grippers import GripperSpec
from gacgn.core.neighbours import kdtree
from gacgn.core.pointcloud import estimate_normals, from_camera_side, viewing_frame
from gacgn.nets.grasp_network import (
    FIT_THRESHOLD,
    GACGN,
    NetworkConfig,
    camera_approaches,
    collate_groupings,
    group_cloud,
    width_quantile,
    widths_for_range,
)
from gacgn.nets.pointnet2 import farthest_point_indices
from gacgn.nets.runtime import device_name, make_encoder, make_heads
from gacgn.nets.weights import ModelInfo, load_network, sha256_of
from gacgn.planning.planner import GraspCandidates, PlanOptions, Scene


@dataclass(frozen=True)
class NetworkInput:
    """What the network sees of a scene. R_world_view (3, 3) the viewing frame; keep (P,) indices into the scene's
    points of the P = num_points input points; xyz (P, 3) float32 those points in the viewing frame (origin at the
    camera); tree their KD-tree; grouping the set-abstraction groupings; point (C,) the prediction points (indices
    into xyz); on_target (T,) which of them lie on the target (indices into point)."""

    R_world_view: np.ndarray
    keep: np.ndarray
    xyz: np.ndarray
    tree: object
    grouping: object
    point: np.ndarray
    on_target: np.ndarray


@dataclass(frozen=True)
class Prediction:
    """The network's outputs for the T prediction points on the target: confidence (T,) in [0, 1]; baselines_view
    (T, 3) unit, viewing frame; approach_probability (T, K) per approach bin; depths (T, K) m per bin; heads the
    raw width heads (for widths_for)."""

    confidence: np.ndarray
    baselines_view: np.ndarray
    approach_probability: np.ndarray
    depths: np.ndarray
    heads: dict


DESCRIPTION = "Gripper-Aware GraspNet: learned grasps with the width and finger depth each needs"


@dataclass
class LearnedGraspGenerator:
    """GACGN network backend. Thresholds are on sigmoid outputs in [0, 1]."""

    weights: pathlib.Path
    name: str = "gacgn"
    description: str = field(default="", init=False)
    """DESCRIPTION and where the encoder runs."""
    target_contacts: int = 768
    """Prediction points on the target: its farthest-point samples at which the network predicts grasps (the rest
    of the network's num_contacts come from the whole cloud), at least 1; at most num_contacts of them are used.
    Fewer make a call cheaper and offer fewer grasps per target (`python bench/bench_network_work.py`)."""
    approach_threshold: float = 0.3
    """Approach bins with at least this probability become candidates (the best bin always does)."""
    max_approaches: int = 3
    fit_threshold: float = FIT_THRESHOLD
    """With width bins: candidates at least this likely to fit the gripper's width range take their
    width within it (see the module docstring)."""
    opening_quantile: float = 0.9
    """With width bins: the fingers approach opened to this quantile of the width distribution within
    the gripper's range (plus the margin), not just its median: a width that comes out short would
    put the far finger into the object."""
    snap_angle: float = float(np.deg2rad(30.0))
    """Radians: a predicted baseline within this angle of the observed inward surface normal at its
    contact takes that normal (snap_to_surface); 0: the network's baselines as they are. The network's
    baselines are off their labels' by a median 19 deg on the test set (model card: baseline_cos_median
    0.946), while an antipodal grasp closes along the normal up to its friction cone: a tilted one
    pushes or twists thin parts as the fingers close, and tilts the approach towards the table."""
    normal_neighbours: int = 16
    """Neighbours in the normals' PCA (snap_to_surface)."""
    view_weight: float = 0.5
    """How much a grasp's score favours approaching from the camera's side (view_factor): such a gripper
    travels through space the camera saw free, where the collision checks know most, and on a table
    it comes from above rather than from under a neighbour or the far side; 0: the network's scores."""
    width_margin: float = PlanOptions().width_margin
    """Metres kept free below the gripper's max_width (the planner's width filter margin)."""
    device: str = "cpu"
    """The torch device of the network ("cpu" or "cuda"; gacgn.nets.runtime.resolve_device): on a CUDA device it
    runs eager."""
    runtime: str = "auto"
    """Where the network's encoder and its grasp heads' torch part run (gacgn.nets.runtime.RUNTIMES): eager, compiled by AOTInductor (cached per
    weights, torch version and CPU), or auto: compiled where a C++ compiler is found, else eager."""
    models: tuple[ModelInfo, ...] = field(default=())
    _model: GACGN | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        self.weights = pathlib.Path(self.weights)
        self._model = load_network(self.weights, self.device, fuse=True)
        if self.target_contacts < 1:
            raise ValueError(f"target_contacts {self.target_contacts}: must be at least 1 (prediction points on the target)")
        digest = sha256_of(self.weights)
        runtime = self.runtime if self.device == "cpu" else "eager"
        self._encoder = make_encoder(self._model, runtime, digest)
        self._heads = make_heads(self._model, runtime, digest)
        self.description = (f"{DESCRIPTION} (encoder: {self._encoder.name}, heads: {'compiled' if self._heads else 'eager'} on "
                            f"{device_name(self.device)}; "
                            f"up to {min(self.target_contacts, self._model.config.num_contacts)} prediction points on the target)")
        self.models = (ModelInfo(self.weights.stem, f"{self.weights.stem}@{digest[:12]}", digest),)

    @property
    def config(self) -> NetworkConfig:
        return self._model.config

    def generate(self, scene: Scene, gripper: GripperSpec, rng: np.random.Generator) -> GraspCandidates:
        """Candidates on the scene: prepare the network's input, predict, decode for this gripper."""
        return self.generate_many([scene], [gripper], rng)[0][0]

    def generate_many(self, scenes: list[Scene], grippers: list[GripperSpec], rng: np.random.Generator) -> list[list[GraspCandidates]]:
        """Candidates [t][g] for several targets of one scene (scenes: the same points, one target mask each) and
        several grippers from one network pass: the input holds every target (prepare), the prediction is decoded
        for each target and gripper. One target gives exactly generate's candidates for each gripper; with several,
        each target's input points and prediction points are its share of one input (target_contacts each, as far
        as num_contacts allows), so its candidates differ from a call for it alone."""
        masks = [s.target_mask for s in scenes]
        union = scenes[0] if len(scenes) == 1 else Scene(scenes[0].points_world, scenes[0].camera_position_world, np.logical_or.reduce(masks))
        net_input = self.prepare(union, rng, masks)
        pred = self.predict(net_input)
        out = []
        for scene in scenes:
            own_input, own_pred = (net_input, pred) if len(scenes) == 1 else self.for_target(net_input, pred, scene.target_mask)
            out.append([self.decode(scene, own_input, own_pred, g) for g in grippers])
        return out

    @staticmethod
    def for_target(net_input: NetworkInput, pred: Prediction, mask: np.ndarray) -> tuple[NetworkInput, Prediction]:
        """The input and prediction restricted to the prediction points on one target (mask (N,) bool over the scene)."""
        rows = mask[net_input.keep[net_input.point[net_input.on_target]]]
        own = NetworkInput(net_input.R_world_view, net_input.keep, net_input.xyz, net_input.tree, net_input.grouping, net_input.point,
                           net_input.on_target[rows])
        index = torch.from_numpy(np.flatnonzero(rows))
        heads = {k: v.index_select(1, index.to(v.device)) for k, v in pred.heads.items()}
        return own, Prediction(pred.confidence[rows], pred.baselines_view[rows], pred.approach_probability[rows], pred.depths[rows], heads)

    def prepare(self, scene: Scene, rng: np.random.Generator, masks: list[np.ndarray] | None = None) -> NetworkInput:
        """The network's input for the scene: num_points points (every target point up to half of them, the rest
        from the scene) in the viewing frame, the prediction points (target_contacts farthest-point samples of the
        target, then of the whole cloud) and their groupings. With several target masks (N,) bool (scene.target_mask
        their union), each target gets its own farthest-point samples, target_contacts each while they fit in three
        quarters of num_contacts, an equal share of those otherwise."""
        cfg = self.config
        cam = scene.camera_position_world
        R = viewing_frame(scene.points_world, cam)
        target = np.flatnonzero(scene.target_mask)
        n = len(scene.points_world)
        keep_target = target if len(target) <= cfg.num_points // 2 else rng.choice(target, cfg.num_points // 2, replace=False)
        kept = np.zeros(n, dtype=bool)
        kept[keep_target] = True
        others = np.flatnonzero(~kept)  # the points not kept as target points, ascending (as np.setdiff1d)
        room = cfg.num_points - len(keep_target)
        keep_other = others if len(others) <= room else rng.choice(others, room, replace=False)
        keep = np.concatenate([keep_target, keep_other])
        if len(keep) < cfg.num_points:
            keep = np.concatenate([keep, rng.choice(keep, cfg.num_points - len(keep))])
        xyz = ((scene.points_world[keep].astype(np.float64) - cam) @ R).astype(np.float32)
        on_target = scene.target_mask[keep]
        seed = int(rng.integers(2**31))
        if masks is None or len(masks) == 1:
            t_local = np.flatnonzero(on_target)
            n_t = min(self.target_contacts, cfg.num_contacts, len(t_local))
            on_targets = t_local[farthest_point_indices(xyz[t_local], n_t, seed)] if n_t else np.zeros(0, np.int64)
        else:
            each = min(self.target_contacts, (3 * cfg.num_contacts // 4) // len(masks))
            parts, taken = [], np.zeros(len(keep), dtype=bool)  # an input point is one target's prediction point at most
            for mask in masks:
                t_local = np.flatnonzero(mask[keep] & ~taken)
                n_t = min(each, len(t_local))
                if n_t:
                    parts.append(t_local[farthest_point_indices(xyz[t_local], n_t, seed)])
                    taken[parts[-1]] = True
            on_targets = np.concatenate(parts) if parts else np.zeros(0, np.int64)
        contacts = np.concatenate([on_targets, farthest_point_indices(xyz, cfg.num_contacts - len(on_targets), seed + 1)])
        tree = kdtree(xyz)  # the input points' tree serves the first ball query and the surface pooling
        centres, groups = group_cloud(xyz, cfg, seed=seed, contacts=contacts, tree=tree)
        point = centres[0]
        return NetworkInput(R, keep, xyz, tree, collate_groupings([(centres, groups)]), point, np.flatnonzero(on_target[point]))

    def predict(self, net_input: NetworkInput) -> Prediction:
        """The network's outputs for the prediction points on the target (stage two runs for those only)."""
        model, sel = self._model, net_input.on_target
        with torch.inference_mode():
            x = torch.from_numpy(net_input.xyz)[None].to(self.device)
            contacts_t, feat = self._encoder.encode(x, net_input.grouping.to(self.device))
            one = model.stage_one(feat)
            select = torch.from_numpy(sel)[None].to(self.device)
            baseline_t = F.normalize(one[0, sel, 1:4], dim=1)[None]
            heads = model.grasp_heads(x, contacts_t, feat, baseline_t, select, trees=[net_input.tree], stage_two=self._heads)
        return Prediction(
            confidence=torch.sigmoid(one[0, sel, 0]).cpu().numpy().astype(np.float64),
            baselines_view=baseline_t[0].cpu().numpy().astype(np.float64),
            approach_probability=torch.sigmoid(heads["approach_logit"][0]).cpu().numpy(),
            depths=heads["depth"][0].cpu().numpy().astype(np.float64),
            heads=heads,
        )

    def decode(self, scene: Scene, net_input: NetworkInput, pred: Prediction, gripper: GripperSpec) -> GraspCandidates:
        """Candidates for `gripper` from the prediction: the best approach bins of each point (those above
        approach_threshold, and always its best), widths for the gripper's range, baselines snapped to the
        surface, scores = confidence x approach probability x p_fit x view factor; world frame."""
        cam = scene.camera_position_world
        sel = net_input.on_target
        w, fit, opening = self.widths_for(pred.heads, gripper)
        p_app, K = pred.approach_probability, self.config.num_approach_bins
        order = np.argsort(-p_app, axis=1)[:, : self.max_approaches]
        rows = np.repeat(np.arange(len(sel)), order.shape[1])
        bins = order.ravel()
        prob = p_app[rows, bins]
        take = (prob >= self.approach_threshold) | (np.tile(np.arange(order.shape[1]), len(sel)) == 0)
        rows, bins, prob = rows[take], bins[take], prob[take]
        b = pred.baselines_view
        b_view = b[rows] / np.linalg.norm(b[rows], axis=1, keepdims=True)
        a_view = camera_approaches(b_view, K)[np.arange(len(rows)), bins]
        original = net_input.keep[net_input.point[sel[rows]]]
        R = net_input.R_world_view
        baselines, approaches = self.snap_to_surface(scene, original, b_view @ R.T, a_view @ R.T)
        contacts = scene.points_world[original].astype(np.float64)
        return GraspCandidates(
            contact_indices=original,
            contacts=contacts,
            baselines=baselines,
            approaches=approaches,
            widths=w[rows],
            depths=pred.depths[rows, bins],
            scores=pred.confidence[rows] * prob * fit[rows] * self.view_factor(contacts, approaches, cam),
            width_verified=np.ones(len(rows), dtype=bool),
            openings=opening[rows],
        )

    def snap_to_surface(
        self, scene: Scene, contact_indices: np.ndarray, baselines: np.ndarray, approaches: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Baselines and approaches (K, 3), world frame, of grasps at contact_indices (K,) (target points of
        the scene), each baseline within snap_angle of the observed inward surface normal at its contact
        replaced by that normal (gacgn.core.pointcloud.estimate_normals over the target's points), and each
        approach made orthogonal to its baseline again (its component along the new baseline removed)."""
        if self.snap_angle <= 0 or not len(contact_indices):
            return baselines, approaches
        target = np.flatnonzero(scene.target_mask)
        unique, inverse = np.unique(contact_indices, return_inverse=True)
        normals = estimate_normals(scene.points_world[target], scene.camera_position_world, self.normal_neighbours,
                                   at=np.searchsorted(target, unique))
        inward = -normals[inverse.reshape(-1)]
        snap = np.einsum("ij,ij->i", baselines, inward) >= np.cos(self.snap_angle)
        baselines = np.where(snap[:, None], inward, baselines)
        approaches = approaches - np.einsum("ij,ij->i", approaches, baselines)[:, None] * baselines
        return baselines, approaches / np.linalg.norm(approaches, axis=1, keepdims=True)

    def view_factor(self, contacts: np.ndarray, approaches: np.ndarray, camera_position: np.ndarray) -> np.ndarray:
        """(K,) score factors in [1 - view_weight, 1] of grasps at contacts (K, 3) approaching along
        approaches (K, 3) (world frame, m): 1 - view_weight + view_weight * clip(-a . v, 0, 1), v the unit
        vector from the contact to the camera (3,) (gacgn.core.pointcloud.from_camera_side, as the geometric backend)."""
        return 1.0 - self.view_weight + self.view_weight * from_camera_side(contacts, approaches, camera_position)

    def widths_for(self, heads: dict[str, torch.Tensor], gripper: GripperSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per selected contact (M',): the width (m) to use for this gripper, the score factor p_fit
        (network.widths_for_range), and the width (m) the fingers must clear on the approach: the opening_quantile of
        the width distribution within the gripper's range (the planner opens PlanOptions.opening_margin beyond it). A
        network with one regressed width gives factor 1 and NaN openings (the planner's rule), as do
        widths not likely to fit (p_fit < fit_threshold) for the opening."""
        w = heads["width"][0].cpu().numpy()
        if "width_logit" not in heads:
            return w.astype(np.float64), np.ones(len(w)), np.full(len(w), np.nan)
        prob = softmax(heads["width_logit"][0].cpu().numpy().astype(np.float64), axis=-1)
        edges = self.config.width_edges
        low, high = gripper.min_width, gripper.max_width - self.width_margin
        width, fit = widths_for_range(w, prob, edges, low, high, self.fit_threshold)
        upper = width_quantile(prob, edges, self.opening_quantile, low, high)
        opening = np.where(fit >= self.fit_threshold, upper, np.nan)
        return width, fit, opening
