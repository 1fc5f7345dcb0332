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
    """Scale of the local mesh (unit-radius local frame) entering the MLP; the authors' clean
    box used 5, their noisy box 1; 5 fits the rabbit, box and noisy box best."""
    alpha: float = 10.0
    """Weight of the vertex (surface) term of loss L3 in the first pass; the paper: 0.5. The
    sample term's Sinkhorn pairs are off by up to a point spacing along the surface, and at 0.5
    the networks learn that tangential scatter; 10 lets the surface targets lead."""
    surface_targets: str = "local"
    """Targets of the alpha term: "polynomial" (the paper: Sinkhorn matches among random samples
    of the polynomial surface fitted to Phi_j) or "local" (each vertex of R2 moved along the
    normal onto a quadric fitted to its ``surface_k`` nearest points: no tangential pull)."""
    surface_k: int = 12
    """Points of each vertex's quadric (``surface_targets="local"``)."""
    surface_robust: int = 2
    """Tukey-reweighted refits of each quadric (0: plain least squares); two refits keep a few
    stray points from pulling the targets."""
    surface_tukey: float = 4.685
    """Tukey's c of those refits, in robust stds of the residuals: points farther than c robust
    stds from the surface get weight 0."""
    surface_bandwidth: float | None = 0.7
    """Gaussian weights of each quadric's points: exp(-(d / h)^2), h this times the vertex's
    distance to its 6th nearest point (None: uniform): nearer points count more, so the quadric
    follows the surface where the vertex is."""
    final_projection: bool = True
    """After fusion, move the vertices of R3 onto their own weighted quadrics (made as the
    targets are, from R3's positions; see ``final_crease``), then apply the strain limit and
    untangling as to the networks' output (with ``surface_targets="local"`` only). The networks
    interpolate most vertices and smooth them; the projection restores the detail."""
    final_crease: float = 3.0
    """The final projection moves a vertex by the share 1 - r / (this x the point spacing) of the
    way (none when negative), r the largest residual of its quadric over its k points: near a
    crease or corner, which no quadric follows, the networks' output stays."""
    final_stderr: float = 0.0
    """The final projection's move of a vertex is also shrunk by this many standard errors of
    its quadric's height at the vertex (``surface_fits.significant_share``; 0: off): a move no
    larger than the fit's own uncertainty follows the noise. Off by default: it helps sparse
    noise but costs the clean curved shapes and the real scan."""
    final_scale_gate: float = 0.75
    """Sparse-noise test of the final projection (:mod:`img_core.steps.fine.scales`; 0: off):
    when the median over R3's vertices of the leave-one-out score of the first ``final_scales``
    quadrics over the narrow ones' is below this, each vertex is projected onto the scale of
    lowest score among those scoring below ``final_scale_margin`` x the narrow one. Clean shapes
    and the real scan score above it and are unchanged; on such a cloud ``keep_better``
    measures the vertices against the chosen quadrics too."""
    final_scale_margin: float = 0.7
    """A wider quadric replaces a vertex's narrow one only when it scores below this times the
    narrow one's leave-one-out score (see ``final_scale_gate``)."""
    final_scales: tuple[tuple[int, float], ...] = ((20, 1.5), (30, 2.0))
    """The wider quadrics tried on sparse noise: (points, factor of the bandwidth); the narrow
    one has ``surface_k`` points and factor 1."""
    final_bandwidth_scale: float = 1.0
    """The final projection's quadrics use ``surface_bandwidth`` times this (the vertex targets
    keep ``surface_bandwidth``): wider quadrics average more points, so a few moved points pull
    them less, at the cost of detail on clean curved surfaces."""
    final_robust: int = 5
    """Tukey refits of the final projection's quadrics (``surface_robust`` for the targets)."""
    final_tukey: float = 2.0
    """Tukey's c of those refits (``surface_tukey`` for the targets). Tighter than the usual
    4.685, so the few moved points of sparse noise stop pulling the surface; for the targets
    the same change cost more than it gained."""
    final_max_noise: float = 0.15
    """The final projection runs only on clouds that read at most this much noise, in point
    spacings (:attr:`~img_core.geometry.cloud.CloudFacts.noise` of the whole cloud): the clean
    benchmark shapes read below it, noisy clouds above, where it followed the noise. The
    inliers of a noisy cloud do not qualify even when they read less: the outliers left among
    them pull the quadrics."""
    max_noise: float = 0.25
    """Fine mapping trains on all points only when the cloud's noise (in point spacings, see
    :class:`~img_core.geometry.cloud.CloudFacts`) is at most this; above it, on the inliers of
    ``outlier_factors`` or not at all. inf: always on all points. The quadric targets follow
    noise, and a check against the noisy cloud itself cannot see it."""
    outlier_factors: tuple[float, ...] = (2.0, 1.5, 1.0, 0.75, 0.5)
    """On a cloud noisier than ``max_noise``, fine mapping first drops the points farther from
    R2 than f robust stds (1.4826 x the median point-to-R2 distance), for each f in turn, and
    runs on the rest with the first f whose noise is within ``max_noise``; when none is, R2 is
    returned. Empty: no removal. Largest first, so that the most points are kept."""
    isolated_factor: float = 4.0
    """On a cloud that reads within ``max_noise``, the points whose offset from R2 differs from
    their neighbours' by more than this many robust stds
    (:func:`~img_core.geometry.inliers.isolated_outliers`) are left out, when they are at
    least ``isolated_share`` of the cloud; inf: never. Sparse noise (a share of points moved off
    a surface the rest lie on exactly) reads low under the median-based noise, and on all points
    the quadric targets follow the moved points."""
    isolated_rounds: int = 3
    """Rounds of the isolated-outlier test (:func:`~img_core.geometry.inliers.isolated_rounds`),
    each on the points the last one kept, for as long as a round flags at least
    ``isolated_share`` of them: with many moved points, the least moved hide among each other
    until the farthest are gone."""
    isolated_max_density: float = 2.0
    """On an R2 with more than this many vertices per cloud point the isolated-outlier test
    floors the cloud's robust std at ``isolated_dense_floor`` point spacings. It was calibrated
    at about one vertex per point; a denser R2 follows the points more closely, the robust std
    shrinks, and clean detail would stand out like noise."""
    isolated_dense_floor: float = 0.04
    """See ``isolated_max_density``: at 0.04 spacings the clean benchmark shapes at 36,002
    vertices stay under ``isolated_share`` while the sparse-noise cells are still found."""
    isolated_share: float = 0.02
    """The isolated outliers are left out only when they are at least this share of the cloud:
    a clean cloud's few flagged points are where R2 bends sharply, not noise."""
    isolated_max_side_share: float = 0.8
    """A round of the isolated-outlier test whose flagged points lie more than this share on
    one side of R2 (and by more than 3 binomial stds; :func:`~img_core.geometry.inliers.one_sided`)
    is R2's own bias and leaves nothing out; 1: no check. Moved points lie inside and outside R2
    alike; where R2 rounds a box's edges or bridges a hollow, the flagged points lie on one side."""
    vertex_rows: float = 2.0
    """The alpha term uses at most this many vertices per local-cloud point (random subset)."""
    epochs: int = 150
    """Training epochs of the first pass (alpha as above); the gain flattens past about 150."""
    epochs_second: int = 0
    """Training epochs of the second pass (fused targets, alpha = 0); the paper has one, but it
    drops the surface term and undid the first pass, so it is off."""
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
    not bring them closer to the cloud (along the normals) keeps R2. Off: it did not help."""
    untangle: bool = True
    """Halve the displacement around every self-intersection R2 lacks, until none is left."""
    keep_better: bool = True
    """Return R2 unchanged when R3 is not closer to the cloud than R2, by the two-sided distance
    of ``finish.cloud_distance`` (no ground truth involved)."""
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
