"""Localization stage configuration (params/localization.yaml, node ``localization_node``)."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass
class LocalizationConfig:
    device: str = "cpu"                  # torch device of the global descriptor network ("cpu", "cuda", ...)
    # --- coarse: global retrieval ---
    descriptor_weights: str = ""         # student checkpoint; "" = lapnav/weights/descriptor_student.pt
    retrieval_n: int = 5                 # N: nearest map frames retrieved by global descriptor distance
    retrieval_rotations: int = 24        # map frames are described at this many in-plane rotations (roll)
    retrieval_grid: int = 3              # global descriptor = whole image + grid x grid cells (1 = whole only)
    # --- co-visibility clusters ---
    covis_voxel: float = 0.002           # m: voxel size of the map points used to count co-observation
    covis_min_shared: int = 20           # voxels two frames must both see to be in one cluster
    max_clusters: int = 3                # clusters tried (largest first) before giving up
    # --- map database ---
    zbuffer_cell_px: int = 4             # px: cell of the coarse z-buffer used for the visibility test
    depth_tolerance: float = 0.05        # relative depth margin of the visibility test (fraction of depth)
    keypoint_search_px: float = 2.0      # px: a keypoint gets a 3D point from map points projected this close
    # --- fine: local features + PnP ---
    features: str = "sift"               # local features: "sift" (accurate) | "orb" (fast, the paper's) | "akaze"
    num_features: int = 1500             # keypoints per image (ORB/SIFT)
    feature_max_width: int = 320         # px: wider images are shrunk to this width for feature extraction (0 = off)
    fast_width: int = 224                # px: queries are first described at this width (faster), at
                                         # feature_max_width only when that fails (0 = off; map unchanged)
    mask_specular: bool = True           # no keypoints on specular highlights (they move with the viewpoint)
    orb_scale_factor: float = 1.2        # ORB pyramid scale step
    orb_levels: int = 8                  # ORB pyramid levels
    ratio_test: float = 0.85             # Lowe ratio of best/second-best descriptor distance
    match_frames_first: int = 2          # cluster frames matched before the first PnP try (all of them next)
    pnp_reprojection_px: float = 3.0     # px: RANSAC inlier threshold of solvePnPRansac
    pnp_iterations: int = 500            # RANSAC iterations
    pnp_confidence: float = 0.999        # RANSAC confidence
    # --- verification (no wrong pose reported as success) ---
    min_inliers: int = 15                # PnP inliers needed for success
    min_inlier_ratio: float = 0.25       # inliers / 2D-3D correspondences needed for success
    max_reprojection_px: float = 1.5     # px: RMS reprojection error of the inliers after refinement
    max_position_std: float = 0.001      # m: 1-sigma camera-centre uncertainty of the PnP solution (2 sigma =
                                         # the 2 mm recall tolerance; 1.5 mm let a 2.9 mm error through)
    max_rotation_std_deg: float = 0.75   # deg: 1-sigma rotation uncertainty (2 sigma = the 1.5 deg tolerance)
    max_pose_distance: float = 1.5       # the pose must lie within this many scene depths of a cluster frame ...
    max_pose_angle_deg: float = 45.0     # deg: ... with optical axes at most this far apart

    def __post_init__(self):
        if self.retrieval_n < 1:
            raise ValueError(f"retrieval_n must be >= 1, got {self.retrieval_n}")
        if self.features not in ("orb", "akaze", "sift"):
            raise ValueError(f"features must be orb, akaze or sift, got {self.features!r}")
        if not 0 < self.ratio_test <= 1:
            raise ValueError(f"ratio_test must be in (0, 1], got {self.ratio_test}")
        if self.min_inliers < 4:
            raise ValueError(f"min_inliers must be >= 4 (PnP), got {self.min_inliers}")
        if self.retrieval_rotations < 1:
            raise ValueError(f"retrieval_rotations must be >= 1, got {self.retrieval_rotations}")
        if not 1 <= self.retrieval_grid <= 8:
            raise ValueError(f"retrieval_grid must be within 1..8, got {self.retrieval_grid}")
        if self.max_clusters < 1:
            raise ValueError(f"max_clusters must be >= 1, got {self.max_clusters}")
