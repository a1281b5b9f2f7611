"""Samplers of ActAIM2's data collection, as torchrl policies (TensorDictModules writing key poses).

None reads ground truth: each sees only the observation (the fused point cloud).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from .. import keys
from ..envs.keypose import CLOSED, NUM_STAGES, OPEN
from .policies import approach_and_move, grasp_sequence, random_unit_quaternions


def clearance(points: torch.Tensor, cloud: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Distance from each of ``points`` ``[B, P, 3]`` to the nearest observed point of ``cloud`` ``[B, N, 3]``."""
    d = torch.cdist(points, cloud)
    if mask is not None:
        d = d.masked_fill(~mask[:, None, :], float("inf"))
    return d.min(-1).values


class RandomSampler(TensorDictModuleBase):
    """ActAIM2's random sampling on the observed point cloud.

    The interaction point p1 is a random point of the cloud, R0 a uniformly
    random rotation, p0 sits ``approach_distance`` behind p1 along R0's approach
    axis, and p2 is p1 moved by a random displacement inside the workspace box.
    A configuration whose p0 or p2 lies inside the observed geometry (closer
    than ``min_clearance`` to a cloud point) is rejected and drawn again.
    Sequence: ``{(p0,R0,open), (p1,R0,open), (p1,R0,closed), (p2,R0,closed)}``.

    Args:
        bounds: ``[2, 3]`` valid area for p1 and p2 (world, metres).
        approach_distance: |p0 - p1|.
        move_distance: ``(min, max)`` of |p2 - p1|.
        min_clearance: how far p0 and p2 must stay from the observed geometry.
        max_tries: draws per sample before keeping the best one.
        seed: the sampler's own generator.

    Keys: reads ``points`` and ``point_mask``; writes ``action`` ``[B, 4, 8]``.
    """

    def __init__(self, bounds: torch.Tensor, *, approach_distance: float = 0.1,
                 move_distance: tuple[float, float] = (0.05, 0.25), min_clearance: float = 0.02,
                 max_tries: int = 16, seed: int | None = None):
        super().__init__()
        self.in_keys = [keys.POINTS, keys.POINT_MASK]
        self.out_keys = [keys.ACTION]
        keys.assert_no_validation_keys(self.in_keys, owner="RandomSampler")
        self.register_buffer("bounds", torch.as_tensor(bounds, dtype=torch.float32))
        self.approach_distance = approach_distance
        self.move_distance = move_distance
        self.min_clearance = min_clearance
        self.max_tries = max_tries
        self.generator = torch.Generator().manual_seed(seed) if seed is not None else None

    def _draw(self, cloud: torch.Tensor, mask: torch.Tensor, T: int):
        B, N, _ = cloud.shape
        g = self.generator
        w = mask.float() + 1e-12
        idx = torch.multinomial(w.cpu(), T, replacement=True, generator=g).to(cloud.device)  # [B, T]
        p1 = cloud.gather(1, idx[..., None].expand(-1, -1, 3))
        q = random_unit_quaternions(B * T, generator=g).to(cloud.device).reshape(B, T, 4)
        p0, p2 = approach_and_move(p1, q, approach_distance=self.approach_distance, move_distance=self.move_distance,
                                   bounds=self.bounds, generator=g)
        return p0, p1, p2, q

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        missing = [k for k in self.in_keys if tensordict.get(k, None) is None]
        if missing:
            raise KeyError(f"RandomSampler needs {missing} (add a FusedPointCloud transform)")
        cloud, mask = tensordict.get(keys.POINTS), tensordict.get(keys.POINT_MASK)
        lead = cloud.shape[:-2]
        cloud, mask = cloud.reshape(-1, *cloud.shape[-2:]), mask.reshape(-1, mask.shape[-1])
        lo, hi = self.bounds[0].to(cloud), self.bounds[1].to(cloud)
        mask = mask & ((cloud >= lo) & (cloud <= hi)).all(-1)
        p0, p1, p2, q = self._draw(cloud, mask, self.max_tries)
        clear = torch.minimum(clearance(p0, cloud, mask), clearance(p2, cloud, mask))  # [B, T]
        inside_box = ((p0 >= lo) & (p0 <= hi)).all(-1)
        score = torch.where(inside_box, clear, clear - 1.0)
        ok = (clear >= self.min_clearance) & inside_box
        # the first draw that passes, else the one with the most clearance
        pick = torch.where(ok.any(1), ok.float().argmax(1), score.argmax(1))
        sel = lambda x: x.gather(1, pick[:, None, None].expand(-1, 1, x.shape[-1])).squeeze(1)  # noqa: E731
        p0, p1, p2, q = sel(p0), sel(p1), sel(p2), sel(q)
        act = grasp_sequence(p0, p1, p2, q)
        tensordict.set(keys.ACTION, act.reshape(*lead, NUM_STAGES, 8))
        return tensordict


# --- heuristic grasp sampling ----------------------------------------------------------------

class AntipodalGraspProposer:
    """Antipodal grasps on a point segment: pairs of points whose normals face each other.

    ``propose(points [N, 3], normals [N, 3], approach_hint [3]) -> list of (centre, approach,
    finger, score)``, best first. The finger axis joins the two contacts; the approach is
    ``approach_hint`` made orthogonal to it. A pair scores by how antipodal its contact
    normals are and by how far its finger axis is from the approach hint.

    Args:
        max_width: the gripper's largest opening (Panda: 0.08 m).
        pairs: candidate pairs drawn per call.
        seed: for the pair draws.
    """

    def __init__(self, *, max_width: float = 0.075, min_width: float = 0.004, pairs: int = 2000, seed: int = 0):
        import numpy as np

        self.max_width, self.min_width, self.pairs = max_width, min_width, pairs
        self.rng = np.random.default_rng(seed)

    def propose(self, points, normals, approach_hint):
        import numpy as np

        n = len(points)
        if n < 2:
            return []
        i = self.rng.integers(0, n, self.pairs)
        j = self.rng.integers(0, n, self.pairs)
        d = points[j] - points[i]
        width = np.linalg.norm(d, axis=1)
        keep = (width > self.min_width) & (width < self.max_width)
        if not keep.any():
            return []
        i, j, d, width = i[keep], j[keep], d[keep], width[keep]
        u = d / width[:, None]
        # antipodal: each contact normal (anti)parallel to the line between the contacts, and the
        # fingers across the approach direction (the gripper closes sideways, not along its approach)
        hint = np.asarray(approach_hint, dtype=np.float64)
        hint = hint / np.linalg.norm(hint)
        score = np.abs((normals[i] * u).sum(1)) * np.abs((normals[j] * u).sum(1)) * (1 - np.abs(u @ hint))
        out = []
        for k in np.argsort(-score)[:16]:
            a = hint - (hint @ u[k]) * u[k]
            if np.linalg.norm(a) < 1e-3:
                continue
            out.append(((points[i[k]] + points[j[k]]) / 2, a / np.linalg.norm(a), u[k], float(score[k])))
        return out


def handle_segments(points, *, plane_distance: float = 0.01, eps: float = 0.02, min_points: int = 10,
                    max_extent: float = 0.3, max_offset: float = 0.15):
    """Segments of a cloud that look like handles or buttons, and the dominant plane's normal.

    The dominant plane (a cabinet front, a wall, a door) is fitted with RANSAC and
    removed; DBSCAN splits the rest into segments; a segment is kept when it is
    small (largest extent below ``max_extent``) and stands off the plane by at
    most ``max_offset``.

    Returns ``(segments: list of index arrays, normal [3] or None)``.
    """
    import numpy as np
    import open3d as o3d

    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 3 * min_points:
        return [], None
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    plane, inliers = pcd.segment_plane(plane_distance, 3, 200)
    normal = np.asarray(plane[:3]) / np.linalg.norm(plane[:3])
    rest = np.setdiff1d(np.arange(len(pts)), np.asarray(inliers))
    if len(rest) < min_points:
        return [], normal
    labels = np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts[rest])).cluster_dbscan(
        eps=eps, min_points=min_points))
    segments = []
    for lab in set(labels.tolist()) - {-1}:
        idx = rest[labels == lab]
        seg = pts[idx]
        extent = np.ptp(seg, axis=0).max()
        offset = np.abs(seg @ normal + plane[3]).max()
        if extent <= max_extent and offset <= max_offset:
            segments.append(idx)
    return segments, normal


class GraspHeuristicSampler(RandomSampler):
    """ActAIM2's heuristic grasp sampling: grasp a handle- or button-like segment of the cloud.

    Crops the cloud to ``bounds``, removes the dominant plane, segments the rest
    with DBSCAN, keeps handle-like segments (:func:`handle_segments`), proposes
    grasps with a pluggable ``proposer`` (default :class:`AntipodalGraspProposer`,
    normals from open3d) and uses the best as p1 / R0; p0 and p2 are drawn as in
    :class:`RandomSampler`. With no handle-like segment it falls back to random sampling.
    """

    def __init__(self, bounds: torch.Tensor, *, proposer=None, top_k: int = 3, **kwargs):
        super().__init__(bounds, **kwargs)
        self.proposer = proposer or AntipodalGraspProposer(seed=0 if self.generator is None else
                                                           int(torch.randint(0, 2**31, (1,), generator=self.generator)))
        self.top_k = top_k

    def _grasp(self, cloud, mask):
        import numpy as np
        import open3d as o3d

        pts = cloud[mask].double().cpu().numpy()
        segments, normal = handle_segments(pts)
        if not segments or normal is None:
            return None
        # the plane normal that points towards the robot (at the origin) is the approach's opposite
        centre = pts.mean(0)
        if normal @ (-centre) < 0:
            normal = -normal
        approach = -normal
        cands = []
        for idx in segments:
            seg = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts[idx]))
            seg.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.02, max_nn=20))
            cands += self.proposer.propose(pts[idx], np.asarray(seg.normals), approach)
        if not cands:
            return None
        cands.sort(key=lambda c: -c[3])
        pick = cands[int(torch.randint(0, min(self.top_k, len(cands)), (1,), generator=self.generator))]
        return pick

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        from ..envs.keypose import look_rotation

        super().forward(tensordict)  # the random draw: kept where no grasp is found, p2 reused otherwise
        cloud, mask = tensordict.get(keys.POINTS), tensordict.get(keys.POINT_MASK)
        act = tensordict.get(keys.ACTION)
        flat_act = act.reshape(-1, NUM_STAGES, 8).clone()
        flat_cloud, flat_mask = cloud.reshape(-1, *cloud.shape[-2:]), mask.reshape(-1, mask.shape[-1])
        lo, hi = self.bounds[0].to(cloud), self.bounds[1].to(cloud)
        grasped = torch.zeros(flat_act.shape[0], dtype=torch.bool, device=cloud.device)
        for b in range(flat_act.shape[0]):
            m = flat_mask[b] & ((flat_cloud[b] >= lo) & (flat_cloud[b] <= hi)).all(-1)
            g = self._grasp(flat_cloud[b], m)
            if g is None:
                continue
            centre, approach, finger, _ = g
            p1 = torch.as_tensor(centre, dtype=torch.float32, device=cloud.device)
            a = torch.as_tensor(approach, dtype=torch.float32, device=cloud.device)
            q = look_rotation(a, torch.as_tensor(finger, dtype=torch.float32, device=cloud.device))
            p0 = (p1 - self.approach_distance * a).clamp(lo, hi)
            move = flat_act[b, 3, :3] - flat_act[b, 1, :3]
            p2 = (p1 + move).clamp(lo, hi)
            flat_act[b, :, :3] = torch.stack([p0, p1, p1, p2])
            flat_act[b, :, 3:7] = q
            grasped[b] = True
        tensordict.set(keys.ACTION, flat_act.reshape(act.shape))
        tensordict.set(keys.SAMPLER_GRASP_FOUND, grasped.reshape(act.shape[:-2]))
        return tensordict


# --- GMM adaptive sampling -------------------------------------------------------------------

class GMMAdaptiveSampler(TensorDictModuleBase):
    """ActAIM2's adaptive sampling: cluster the successes' task embeddings, then sample actions per cluster.

    :meth:`fit` fits a K-component Gaussian mixture (scikit-learn) to the task
    embeddings of the successful trajectories so far (reduced by PCA), labels each
    trajectory with its cluster, and fits a Gaussian mixture over the action
    vectors of each cluster. ``forward`` then draws an equal number of actions
    from every cluster (round-robin over the batch) and writes them with their
    ``cluster``.

    Args:
        bounds: ``[2, 3]`` box the sampled positions are clipped to.
        num_clusters: K of the embedding mixture.
        action_components: components of each cluster's action mixture (at most the cluster's size).
        pca_dim: embedding dimensions kept before clustering.
        seed: for the mixtures and the draws.
    """

    def __init__(self, bounds: torch.Tensor, *, num_clusters: int = 8, action_components: int = 3,
                 pca_dim: int = 16, seed: int = 0):
        super().__init__()
        self.in_keys = []
        self.out_keys = [keys.ACTION, keys.CLUSTER]
        self.register_buffer("bounds", torch.as_tensor(bounds, dtype=torch.float32))
        self.num_clusters, self.action_components, self.pca_dim, self.seed = num_clusters, action_components, pca_dim, seed
        self.action_models: list = []
        self._next = 0

    def fit(self, embeddings: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Fit on successes: ``embeddings [M, ...]``, ``actions [M, 4, 8]``; returns each one's cluster ``[M]``."""
        import numpy as np
        from sklearn.decomposition import PCA
        from sklearn.mixture import GaussianMixture

        X = embeddings.reshape(embeddings.shape[0], -1).double().cpu().numpy()
        M = X.shape[0]
        if M < 2:
            raise ValueError(f"GMMAdaptiveSampler.fit needs at least 2 successful trajectories, got {M}")
        K = min(self.num_clusters, M)
        Z = PCA(min(self.pca_dim, M, X.shape[1]), random_state=self.seed).fit_transform(X)
        labels = GaussianMixture(K, covariance_type="diag", random_state=self.seed, reg_covar=1e-6).fit_predict(Z)
        A = actions.reshape(M, -1).double().cpu().numpy()
        self.action_models = []
        for k in np.unique(labels):
            Ak = A[labels == k]
            comps = max(1, min(self.action_components, len(Ak) - 1)) if len(Ak) > 1 else 1
            if len(Ak) == 1:  # a single success: a tight Gaussian around it
                Ak = np.concatenate([Ak, Ak + 1e-3 * np.random.default_rng(self.seed).standard_normal(Ak.shape)])
            self.action_models.append(GaussianMixture(comps, covariance_type="diag", random_state=self.seed,
                                                      reg_covar=1e-4).fit(Ak))
        return torch.as_tensor(labels)

    @property
    def fitted_clusters(self) -> int:
        return len(self.action_models)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if not self.action_models:
            raise RuntimeError("GMMAdaptiveSampler: call fit() on successful trajectories first")
        shape = tensordict.batch_size
        n = int(torch.Size(shape).numel())
        K = len(self.action_models)
        clusters = (torch.arange(n) + self._next) % K
        self._next = (self._next + n) % K
        out = torch.zeros(n, NUM_STAGES * 8)
        for k in range(K):
            sel = (clusters == k).nonzero().squeeze(-1)
            if len(sel):
                samples, _ = self.action_models[k].sample(len(sel))
                out[sel] = torch.as_tensor(samples, dtype=torch.float32)[torch.randperm(len(sel))]
        act = out.reshape(n, NUM_STAGES, 8)
        lo, hi = self.bounds[0], self.bounds[1]
        act[..., :3] = act[..., :3].clamp(lo, hi)
        q = act[..., 3:7]
        act[..., 3:7] = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        act[..., 7] = torch.tensor([OPEN, OPEN, CLOSED, CLOSED])
        device = tensordict.device or "cpu"
        tensordict.set(keys.ACTION, act.reshape(*shape, NUM_STAGES, 8).to(device))
        tensordict.set(keys.CLUSTER, clusters.reshape(shape).to(device))
        return tensordict
