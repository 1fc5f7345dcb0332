"""Configuration of the fine local mapping stage (iMG step 3)."""

from __future__ import annotations

from dataclasses import dataclass

from img_core.errors import InputError


@dataclass(frozen=True)
class FineConfig:
    """Options of fine local mapping; every default is meant to work without per-object tuning.

    Lengths given "in spacings" are multiples of the cloud's point spacing (the median distance of
    a point to its nearest neighbour), so the defaults do not depend on the cloud's units.
    """

    tau_e: float | None = None
    """Block fitting-error threshold in cloud units; None derives it from spacing and noise."""
    tau_e_spacings: float = 1.0
    """Derived tau_e: this many point spacings (the authors' clean box: 5 mm at 5 mm spacing)..."""
    tau_e_noise: float = 2.0
    """...plus this many times the estimated noise (robust std of residuals to local planes)."""
    n1: int = 10
    """Initial division: n1 blocks along the longest side of the cloud's bounding box."""
    max_split: int = 4
    """Largest n2 tried when splitting a failing block into n2^3 sub-blocks (the paper: no cap)."""
    order: int = 5
    """Order of the polynomial surface fitted to each block."""
    frame: str = "pca"
    """Fitting frame: "pca" (block's principal axes, height along the least one) or "world" (z)."""
    min_fit_points: int = 6
    """Blocks with fewer points pass the fitting test without a fit (too few to judge)."""
    enlarge: float = 1.01
    """Every block's sides are multiplied by this after merging, so neighbours overlap."""
    ellipse_margin: float = 1.01
    """The enclosing ellipse's axes are multiplied by this, so the farthest vertex is inside."""
    min_axis_edges: float = 1.5
    """Smallest ellipse semi-axis, in mean edge angles of the reference sphere."""
    min_vertices_fraction: float = 0.003
    """Local meshes with fewer vertices than this fraction of the sphere's are dropped."""
    min_points: int = 12
    """Local meshes whose local cloud has fewer points are dropped (over-fitting guard)."""
    beta_3: float = 5.0
    """Scale of the local mesh (unit-radius local frame) entering the MLP; the authors' clean box
    used 5, their noisy box 1; 5 measured best on the rabbit, box and noisy box."""
    alpha: float = 10.0
    """Weight of the vertex (surface) term of loss L3 in the first pass; the paper: 0.5. The
    sample term's Sinkhorn pairs are off by up to a point spacing along the surface, and at 0.5
    the networks learn that tangential scatter (bunny from R2 at 0.348 mm: 0.389 mm at 0.5,
    0.293 mm at 10, with local targets and no second pass)."""
    surface_targets: str = "local"
    """Targets of the alpha term: "polynomial" (the paper: Sinkhorn matches among random samples
    of the polynomial surface fitted to Phi_j) or "local" (each vertex of R2 moved along the
    normal onto a quadric fitted to its ``surface_k`` nearest points: no tangential pull)."""
    surface_k: int = 12
    """Points of each vertex's quadric (``surface_targets="local"``)."""
    surface_robust: int = 2
    """Tukey-reweighted refits of each quadric (0: plain least squares). Bunny, R2 projected
    straight onto the quadrics: 0.268 mm plain, 0.255 mm with 2 refits."""
    surface_tukey: float = 4.685
    """Tukey's c of those refits, in robust stds of the residuals: points farther than c robust
    stds from the surface get weight 0."""
    surface_bandwidth: float | None = 0.7
    """Gaussian weights of each quadric's points: exp(-(d / h)^2), h this times the vertex's
    distance to its 6th nearest point (None: uniform). R2 projected onto the quadrics, bunny:
    0.255 -> 0.199 mm at 2,562 vertices, 0.186 -> 0.114 mm at 36,002 (h factor 1.0: 0.210 and
    0.136, 0.5: 0.210 and 0.120)."""
    final_projection: bool = True
    """After fusion, move the vertices of R3 onto their own weighted quadrics (made as the
    targets are, from R3's positions; see ``final_crease``), then apply the strain limit and
    untangling as to the networks' output (with ``surface_targets="local"`` only). The networks
    interpolate most vertices and smooth them. bench_fine from one R2, seed 0, fine PM in mm,
    off -> on: bunny 0.249 -> 0.230, box 0.174 -> 0.168 at ``final_crease`` 1 (0.152 at 3)."""
    final_crease: float = 3.0
    """The final projection moves a vertex by the share 1 - r / (this x the point spacing) of the
    way (none when negative), r the largest residual of its quadric over its k points: near a
    crease or corner, which no quadric follows, the networks' output stays. bench_fine from one
    R2 (seed 0), fine PM in mm, rabbit / Max Planck / box at 2,562 vertices, then rabbit / box at
    36,002: 0.4: 0.243 / - / 0.169; 1: 0.230 / 0.133 / 0.168, 0.167 / 0.163; 2: 0.218 / 0.127 /
    0.157; 3: 0.216 / 0.123 / 0.152, 0.139 / 0.142; 5: - / 0.121 / 0.148, - / 0.138; 8: box
    0.162, 0.150; ungated: 0.218 / 0.120 / 0.204, 0.136 / 0.203. The iPhone scan at 2,562: 1.532
    at 1, 1.523 at 5; at 36,002 (R2 1.530, no projection 1.551): 1.543 at 1, 1.534 at 3, 1.668
    at 5 (its truth -> mesh half rose from 1.70 to 2.03 mm)."""
    final_stderr: float = 0.0
    """The final projection's move of a vertex is also shrunk by this many standard errors of
    its quadric's height at the vertex (``surface.significant_share``; 0: off): where the
    quadric's few nearest points scatter (sparse noise, which reads low), a move no larger
    than the fit's own uncertainty follows the noise, not the surface. Off by default: it helps
    the sparse-noise cells and costs the clean curved shapes and the real scan. Fine alone from
    the saved coarse meshes (seed 0), PM in mm at 0 -> 2 -> 3, 2,562 vertices: box 60 % / 1 mm
    0.278 -> 0.259 -> 0.256 (coarse 0.249), 40 % / 1 mm 0.209 -> 0.203 -> 0.202 (0.201), 20 %
    / 3 mm 0.180 -> 0.178 -> 0.177, Max Planck 40 % / 1 mm 0.183 -> 0.178 -> 0.176 (0.170),
    rabbit 20 % / 1 mm 0.200 -> 0.199 -> 0.199; clean box 0.135 at all three, clean rabbit
    0.1563 -> 0.1573 -> 0.1583, clean Max Planck 0.0984 -> 0.0997 -> 0.1004, the iPhone scan
    1.2489 -> 1.2505 (at 2); 36,002 vertices (with the unfloored isolated test, at 2): rabbit
    0.1191 -> 0.1202, box 0.1275 -> 0.1267, Max Planck 0.0788 -> 0.0776."""
    final_scale_gate: float = 0.75
    """Sparse-noise test of the final projection (:mod:`img_core.steps.fine.scales`; 0: off): when
    the median over R3's vertices of the leave-one-out score of the first ``final_scales``
    quadrics over the narrow ones' is below this, each vertex is projected onto the scale of
    lowest score among those scoring below ``final_scale_margin`` x the narrow one. Seed 0,
    2,562 vertices, fine PM in mm from the same fused R3, off -> on: box 60 % / 1 mm 0.279 ->
    0.239 (coarse 0.249; ratio 0.66), Max Planck 40 % / 1 mm 0.184 -> 0.167 (coarse 0.170,
    ratio 0.71), box 40 % / 1 mm 0.210 -> 0.185 (coarse 0.201, ratio 0.63), at 36,002 vertices
    0.245 -> 0.183 (coarse 0.216, ratio 0.56); the clean shapes (ratios 0.89-4.4) and the iPhone
    scan (0.80 / 0.81) are unchanged. At 0.8 the scan went 1.243 -> 1.254. On such a cloud
    ``keep_better`` measures the vertices against the chosen quadrics too. See
    docs/benchmark-history.md for the rest of the grid."""
    final_scale_margin: float = 0.7
    """A wider quadric replaces a vertex's narrow one only when it scores below this times the
    narrow one's leave-one-out score (see ``final_scale_gate``)."""
    final_scales: tuple[tuple[int, float], ...] = ((20, 1.5), (30, 2.0))
    """The wider quadrics tried on sparse noise: (points, factor of the bandwidth); the narrow
    one has ``surface_k`` points and factor 1."""
    final_bandwidth_scale: float = 1.0
    """The final projection's quadrics use ``surface_bandwidth`` times this (the vertex targets
    keep ``surface_bandwidth``): wider quadrics average more points, so a few moved points pull
    them less, at the cost of detail on clean curved surfaces. bench_fine from one R2 (seed 0),
    with the earlier Tukey weights (``final_tukey`` 4.685, 2 refits), fine PM in mm at 1 / 1.5 /
    2.5: box with noise 20 % / 3 mm 0.304 / 0.275 / 0.281 (R2 0.253),
    40 % / 1 mm 0.245 / 0.225 / 0.242 (R2 0.230), 20 % / 5 mm 0.326 / 0.324 / 0.343 (R2 0.293);
    clean box 0.149 / 0.150 / 0.187, Max Planck 0.115 / 0.120 / 0.130, rabbit 0.197 / 0.205 /
    0.221. Those boxes read 0.10, 0.07 and 0.14 spacings, under ``final_max_noise``: 80 % of
    their points lie exactly on planes, so the median-based noise misses the moved 20 %.
    Without the projection they end at 0.242, 0.224 and 0.275, below R2."""
    final_robust: int = 5
    """Tukey refits of the final projection's quadrics (``surface_robust`` for the targets)."""
    final_tukey: float = 2.0
    """Tukey's c of those refits (``surface_tukey`` for the targets). Tighter than the usual
    4.685, so the few moved points of sparse noise stop pulling the surface: bench_fine from one
    R2 (seed 0), fine PM in mm at c 4.685 with 2 refits -> c 2 with 5: box with noise 20 % / 3
    mm 0.304 -> 0.276 (R2 0.253), 20 % / 5 mm 0.326 -> 0.275 (R2 0.293), 40 % / 1 mm 0.245 ->
    0.245, 60 % / 1 mm 0.287 -> 0.292; clean box 0.149 -> 0.143, Max Planck 0.115 -> 0.117,
    rabbit 0.197 -> 0.198, iPhone scan 1.489 -> 1.486; at 36,002 vertices box 0.141 -> 0.133,
    Max Planck 0.079 -> 0.080, rabbit 0.142 -> 0.140. For the targets the same change cost
    more (clean box 0.150, 60 % / 1 mm 0.295)."""
    final_max_noise: float = 0.15
    """The final projection runs only on clouds that read at most this much noise, in point
    spacings (``surface.surface_noise`` of the whole cloud): the clean benchmark shapes read
    0.00-0.12. Sparse noise reads low (see ``final_bandwidth_scale``). On the noisy boxes
    (0.19) it followed the noise (one seed, 40 % / 3 mm: 0.379 -> 0.396 mm against coarse
    0.390; the authors' noised box 0.340 -> 0.350). The inliers of a noisy cloud do not qualify
    even when they read less: the outliers left among them pull the quadrics (an ellipsoid with
    40 % of its points moved, inliers at 0.07 spacings: PM x1000 1.97 without the projection,
    2.54 at ``final_crease`` 1, 3.25 at 5; R2 3.18)."""
    max_noise: float = 0.25
    """Fine mapping trains on all points only when the cloud's noise (``surface.surface_noise``)
    is at most this many point spacings; above it, on the inliers of ``outlier_factors`` or not
    at all. inf: always on all points. The quadric targets follow noise: on Max Planck with the
    paper's noise 40 % / 3 mm (0.40 spacings) R3 on all points was 0.416 mm against R2's
    0.345 mm, and a check against the noisy cloud itself cannot see it (on its inliers: 0.270 mm).
    Clean benchmark shapes: 0.00-0.12. Lowered to 0.15, the bunny with noise 20 % / 1 mm (0.16)
    trains on its inliers and ends at 0.327 mm against 0.300 mm on all points."""
    outlier_factors: tuple[float, ...] = (2.0, 1.5, 1.0, 0.75, 0.5)
    """On a cloud noisier than ``max_noise``, fine mapping first drops the points farther from
    R2 than f robust stds (1.4826 x the median point-to-R2 distance), for each f in turn, and
    runs on the rest with the first f whose noise is within ``max_noise``; when none is, R2 is
    returned. Empty: no removal. Inlier noise in spacings at f = 2 / 1 / 0.5 (bench R2 meshes):
    Max Planck 40 % / 3 mm 0.15 / 0.09 / 0.07, bunny 40 % / 5 mm 0.28 / 0.19 / 0.16, bunny
    60 % / 5 mm 0.54 / 0.34 / 0.22."""
    isolated_factor: float = 4.0
    """On a cloud that reads within ``max_noise``, the points whose offset from R2 differs from
    their neighbours' by more than this many robust stds (:func:`img_core.geometry.inliers.
    isolated_outliers`) are left out, when they are at least ``isolated_share`` of the cloud;
    inf: never. The noise reading is a median, and sparse noise (a share of points moved off a
    surface the rest lie on exactly) reads low under it: the box with 20 % of its points moved
    by up to 3 mm reads 0.10 spacings, less than the clean bunny's 0.12. On all points the
    quadric targets followed the moved points: R2's vertices projected onto them lay 0.34 mm
    from the box, R2 itself 0.20. From the benchmark's coarse meshes (seed 0, 2,562 vertices),
    fine PM in mm, all points -> factor 6 -> factor 4 (R2): box 20 % / 3 mm 0.265 -> 0.185 ->
    0.179 (0.197), box 40 % / 1 mm 0.235 -> 0.228 -> 0.216 (0.201), Max Planck 20 % / 1 mm
    0.144 -> 0.135 -> 0.132 (0.139), bunny 20 % / 3 mm 0.271 -> 0.255 -> 0.245 (0.264). Over the
    14 noisy grid cells that read within ``max_noise``, fine farther than coarse in 6 with
    one round (5 with ``isolated_rounds`` 3), 11 before; farther than before in 2 (Max
    Planck 40 % / 1 mm 0.173 -> 0.184, bunny 40 % / 1 mm 0.243 -> 0.248); see
    docs/benchmark-history.md. The clean shapes flag 22-26 points at 4, under
    ``isolated_share``, so they are untouched."""
    isolated_rounds: int = 3
    """Rounds of the isolated-outlier test (:func:`~img_core.geometry.inliers.isolated_rounds`),
    each on the points the last one kept, for as long as a round flags at least ``isolated_share``
    of them. With many moved points, the least moved hide among each other until the farthest are
    gone. From the benchmark's coarse meshes (seed 0, 2,562 vertices), fine PM in mm, 1 round ->
    3 (points left out): box 40 % / 3 mm 0.356 -> 0.320 (312 -> 421; coarse 0.326), 40 % / 1 mm
    0.216 -> 0.209 (213 -> 295), 20 % / 1 mm 0.163 -> 0.160, 20 % / 3 mm 0.179 -> 0.180, Max
    Planck 20 % / 3 mm 0.144 -> 0.139; the other noisy cells stop after one round (see
    docs/benchmark-history.md)."""
    isolated_max_density: float = 2.0
    """On an R2 with more than this many vertices per cloud point the isolated-outlier test
    floors the cloud's robust std at ``isolated_dense_floor`` point spacings. It was calibrated
    at 2,562 vertices for 2,500 points; a denser R2 follows the points far more closely, the
    robust std shrinks (Max Planck 0.033 -> 0.0074 spacings at 36,002 vertices), and clean
    detail stands out like noise: unfloored, the clean benchmark shapes flagged 114-133 points
    at 36,002 vertices (4.6-5.3 %, over ``isolated_share``), and leaving them out cost fine
    mapping dearly (seed 0, from the saved coarse meshes, fine PM in mm unfloored -> not run:
    Max Planck 0.0788 -> 0.0622 (coarse 0.0732), rabbit 0.1191 -> 0.1034, box 0.1275 ->
    0.1250)."""
    isolated_dense_floor: float = 0.04
    """See ``isolated_max_density``. At 36,002 vertices, first-round flags unfloored / at 0.02 /
    0.04 / 0.06 spacings: clean Max Planck 133 / 54 / 22 / 16, rabbit 123 / 110 / 41 / 19, box
    114 / 1 / 0 / 0 (so at 0.04 all stay under ``isolated_share``), the box with 20 % of its
    points moved by 3 mm 415 / 327 / 246 / 189. Fine PM in mm at 36,002 vertices (seed 0,
    from the saved coarse meshes), test off / floored at 0.04 / unfloored: box 20 % / 3 mm
    0.270 / 0.196 / 0.188 (coarse 0.215), Max Planck 20 % / 1 mm 0.121 / 0.110 / 0.105 (coarse
    0.117); the clean shapes as with the test off."""
    isolated_share: float = 0.02
    """The isolated outliers are left out only when they are at least this share of the cloud:
    a clean cloud's few flagged points are where R2 bends sharply, not noise (dropping the 95
    that a global-only test flagged on clean Max Planck cost 0.013 mm)."""
    isolated_max_side_share: float = 0.8
    """A round of the isolated-outlier test whose flagged points lie more than this share on
    one side of R2 (and by more than 3 binomial stds; :func:`~img_core.geometry.inliers.one_sided`)
    R2's own bias and leaves nothing out; 1: no check. Moved points lie inside and outside R2
    alike: over the benchmark's noisy cells (seed 0, 2,562 vertices) every round that counted
    had 41-64 % of its points outside. Where R2 rounds a clean box's edges the points there
    all lie outside (95-96 % of the flagged), where it bridges the clean rabbit's hollows
    inside (88 %). The box's seed 4 at 2466140 flagged 54 points (2.2 %, over
    ``isolated_share``) and its fine mesh reached 0.153 mm, the other seeds 0.134-0.136."""
    vertex_rows: float = 2.0
    """The alpha term uses at most this many vertices per local-cloud point (random subset)."""
    epochs: int = 150
    """Training epochs of the first pass (alpha as above). Bunny from one R2 (0.348 mm): 0.284 mm
    after 100 (34 s), 0.274 mm after 150 (44 s)."""
    epochs_second: int = 0
    """Training epochs of the second pass (fused targets, alpha = 0); the paper has one, but it
    drops the surface term and undid the first pass (bunny: 0.350 mm with 30 epochs against
    0.298 mm without)."""
    keep_point_weight: float = 1.0
    """Weight of a point itself in its fused pass-2 target (outputs weigh w^F <= 1; 0: paper)."""
    lr: float = 1e-3
    """Adam learning rate (at the start of each pass)."""
    lr_final: float = 1e-4
    """Learning rate at the end of each pass (cosine decay); 0 or less: constant ``lr``."""
    residual: bool = True
    """MLPs learn the displacement from the local mesh, not the position (faster, no fold-over)."""
    max_strain: float = 1.0
    """R3 - R2 may change any edge by at most this fraction of its length (fold-over guard)."""
    holdout: float = 0.0
    """Fraction of each local mesh's sample pairs kept out of training; a mesh whose network does
    not bring them closer to the cloud (along the normals) keeps R2. Off: over 3 seeds 0.2 gave
    box 0.265 vs 0.270 mm, noisy box 0.371 vs 0.365, rabbit 0.472 vs 0.457."""
    untangle: bool = True
    """Halve the displacement around every self-intersection R2 lacks, until none is left."""
    keep_better: bool = True
    """Return R2 unchanged when R3 is not closer to the cloud than R2, by the two-sided distance
    of ``stage.cloud_distance`` (no ground truth involved)."""
    residual_gain: float = 1.0
    """Residual mode: the displacement is this times the network output (smaller: gentler
    first Adam steps, which otherwise throw every vertex about by a sizeable fraction of its
    local mesh)."""
    top_k: int = 3
    """Each vertex is the weighted mean of the outputs of its top_k highest-weight local meshes."""
    max_rows_per_chunk: int = 40_000
    """Padded rows (MLPs x points) trained together; bounds the activations' memory."""
    max_models_per_chunk: int = 64
    """MLPs trained together (each holds 0.43 M parameters, 4x that with gradients and Adam)."""

    def __post_init__(self) -> None:
        if self.tau_e is not None and not self.tau_e > 0:
            raise InputError(f"fine tau_e must be positive or None, got {self.tau_e}")
        if self.surface_targets not in ("polynomial", "local"):
            raise InputError("fine surface_targets must be 'polynomial' or 'local', "
                             f"got {self.surface_targets!r}")
        if self.frame not in ("pca", "world"):
            raise InputError(f"fine frame must be 'pca' or 'world', got {self.frame!r}")
        if self.n1 < 1 or self.max_split < 2 or not 1 <= self.order <= 8:
            raise InputError("fine n1 must be >= 1, max_split >= 2 and order in 1..8")
        if self.enlarge < 1.0 or self.ellipse_margin < 1.0:
            raise InputError("fine enlarge and ellipse_margin must be >= 1")
        if self.top_k < 1 or self.epochs < 0 or self.epochs_second < 0:
            raise InputError("fine top_k must be >= 1 and epochs >= 0")
        if not self.max_strain > 0:
            raise InputError(f"fine max_strain must be positive (inf: off), got {self.max_strain}")
        if not 0 <= self.holdout < 1:
            raise InputError(f"fine holdout must be in [0, 1), got {self.holdout}")
        if not (self.surface_tukey > 0 and self.final_tukey > 0):
            raise InputError("fine surface_tukey and final_tukey must be positive, got "
                             f"{self.surface_tukey} and {self.final_tukey}")
        if self.final_robust < 0:
            raise InputError(f"fine final_robust must be >= 0, got {self.final_robust}")
        if self.surface_k < 3 or self.surface_robust < 0 or not self.max_noise >= 0:
            raise InputError("fine surface_k must be >= 3, surface_robust >= 0, max_noise >= 0")
        if self.surface_bandwidth is not None and not self.surface_bandwidth > 0:
            raise InputError("fine surface_bandwidth must be positive or None, "
                             f"got {self.surface_bandwidth}")
        if not all(f > 0 for f in self.outlier_factors):
            raise InputError(f"fine outlier_factors must be positive, got {self.outlier_factors}")
        if not self.final_max_noise >= 0:
            raise InputError(f"fine final_max_noise must be >= 0, got {self.final_max_noise}")
        if not self.final_bandwidth_scale > 0:
            raise InputError("fine final_bandwidth_scale must be positive, "
                             f"got {self.final_bandwidth_scale}")
        if not self.isolated_dense_floor >= 0:
            raise InputError("fine isolated_dense_floor must be >= 0, "
                             f"got {self.isolated_dense_floor}")
        if not self.isolated_max_density > 0:
            raise InputError("fine isolated_max_density must be positive, "
                             f"got {self.isolated_max_density}")
        if self.isolated_rounds < 1:
            raise InputError(f"fine isolated_rounds must be >= 1, got {self.isolated_rounds}")
        if not 0.5 <= self.isolated_max_side_share <= 1.0:
            raise InputError("fine isolated_max_side_share must be in [0.5, 1], "
                             f"got {self.isolated_max_side_share}")
        if not self.final_stderr >= 0:
            raise InputError(f"fine final_stderr must be >= 0, got {self.final_stderr}")
        if not self.final_scale_gate >= 0 or not 0 < self.final_scale_margin <= 1:
            raise InputError("fine final_scale_gate must be >= 0 and final_scale_margin in "
                             f"(0, 1], got {self.final_scale_gate} and {self.final_scale_margin}")
        if not all(len(s) == 2 and s[0] >= 9 and s[1] > 0 for s in self.final_scales):
            raise InputError("fine final_scales must be (points >= 9, bandwidth factor > 0) "
                             f"pairs, got {self.final_scales}")
        if not self.final_crease > 0:
            raise InputError(f"fine final_crease must be positive, got {self.final_crease}")
        if not self.residual_gain > 0:
            raise InputError(f"fine residual_gain must be positive, got {self.residual_gain}")
        if self.beta_3 <= 0 or self.lr <= 0 or self.alpha < 0 or self.vertex_rows <= 0:
            raise InputError("fine beta_3, lr and vertex_rows must be positive, alpha >= 0")
