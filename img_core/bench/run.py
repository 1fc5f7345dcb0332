"""iMG benchmark: the paper's Experiments 1-4 on its data, tables beside the paper's numbers.

    python -m img_core.bench [--experiments 1,2,3,4] [--ref-vertices 2562,36002] [--seeds 5]
        [--first-seed 0] [--json runs.json] [--load earlier.json ...]
        [--shapes rabbit,maxplanck,box] [--quick] [--markdown] [--out docs/benchmark.md]
        [--data DIR] [--device auto] [--sinkhorn] [--floors] [--all]

    python -m img_core.bench --experiments none --floors   # the accuracy floors alone, seconds

Progress goes to stderr, tables to stdout. Every number is the PM distance in mm (mean ± std over
the iMG seeds 0..S-1, one fixed input cloud per case, as in the paper), with the default
configuration: unlike the paper, nothing is tuned per object. The protocol (sizes, point
reduction, noise, which box ground truth) is documented in :mod:`img_core.bench.data`.

Cost: every (shape, condition, reference size) is S full iMG runs. Experiment 2 alone is 9 noise
cells x 3 shapes per reference size; use --ref-vertices 2562 and fewer seeds on a CPU. Long runs
can be split: ``--first-seed 3 --seeds 2 --json b.json`` adds seeds 3-4 to an earlier ``a.json``,
and ``--load a.json b.json`` prints the merged tables without running anything it already has.

Over 400 lines: the one command, its runner and the four experiments' tables, which share the
runner's cache and its formatting helpers; outside the library, imported by nothing in it.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from img_core.api import PRECISIONS, generate, precision_name, resolve_device, resolve_precision
from img_core.bench import data as bd
from img_core.config import STAGES, ImgConfig, scaled_epochs
from img_core.errors import ImgError, InputError
from img_core.geometry import metrics
from img_core.reference import ReferenceMesh, icosphere_reference
from img_core.training.runtime import retain_freed_memory

log = logging.getLogger("img_core.bench")

CLEAN = "clean"


@dataclass(frozen=True)
class StageMetrics:
    """One stage of one run: PM distance (mm) and its two halves, seconds, self-intersections."""

    stage: str
    pm: float
    mesh_to_truth: float
    truth_to_mesh: float
    seconds: float
    self_intersections: int
    pm_aligned: float | None = None
    """PM distance to ``Shape.aligned_truth_vertices`` (the cube the box cloud lies on); None
    for shapes without one and in records written before it existed."""


Runs = list[dict[str, StageMetrics]]
"""Per seed, the metrics of each stage by name."""


@dataclass
class Runner:
    """Runs iMG on a case for every seed, once: results are cached by (shape, condition, V)."""

    config: ImgConfig
    seeds: int
    device: str
    self_intersections: bool = True
    first_seed: int = 0
    cache: dict[tuple[str, str, int], Runs] = field(default_factory=dict, init=False)
    seed_ids: dict[tuple[str, str, int], list[int]] = field(default_factory=dict, init=False)
    used: set[tuple[str, str, int]] = field(default_factory=set, init=False)
    """The cases the tables asked for (``run``), run or loaded: loaded cases that no table
    uses do not count in the seeds line."""
    _refs: dict[int, ReferenceMesh] = field(default_factory=dict, init=False, repr=False)

    def reference(self, n: int) -> ReferenceMesh:
        if n not in self._refs:
            self._refs[n] = icosphere_reference(n, self.config.tau_a)
        return self._refs[n]

    def run(self, shape: bd.Shape, condition: str, points: np.ndarray, n: int) -> Runs:
        """Metrics of every seed on ``points`` (N, 3) mm vs the shape's truth, V = ``n``."""
        key = (shape.name, condition, n)
        self.used.add(key)
        if key in self.cache:
            return self.cache[key]

        ref = self.reference(n)
        runs = []
        seeds = list(range(self.first_seed, self.first_seed + self.seeds))
        for seed in seeds:
            log.info("%s %s V=%d seed %d: %d points", shape.name, condition, n, seed, len(points))
            gen = generate(points, ref, STAGES, self.config, seed, self.device, _progress)
            per_stage = {}
            for st in gen.stages:
                pm = metrics.pm_distance(
                    st.vertices, gen.faces, shape.truth_vertices, shape.truth_faces
                )
                aligned = None
                if shape.aligned_truth_vertices is not None:
                    aligned = float(metrics.pm_distance(
                        st.vertices, gen.faces, shape.aligned_truth_vertices, shape.truth_faces
                    ).value)
                si = st.self_intersections(gen.faces) if self.self_intersections else -1
                per_stage[st.name] = StageMetrics(
                    st.name,
                    float(pm.value),
                    float(pm.mesh_to_truth),
                    float(pm.truth_to_mesh),
                    st.seconds,
                    int(si),
                    aligned,
                )
                log.info(
                    "  %-6s PM %.3f mm  %.1f s  self-int %d", st.name, pm.value, st.seconds, si
                )
            runs.append(per_stage)
        self.cache[key] = runs
        self.seed_ids[key] = seeds
        return runs

    def load(self, records: Sequence[dict]) -> None:
        """Take earlier runs (``--json`` records) as done: their cases are not run again. Records
        of one case merge by seed (a seed seen twice keeps its first record); a case loaded
        before is replaced."""
        merged: dict[tuple[str, str, int], dict[int, dict[str, StageMetrics]]] = {}
        for rec in records:
            key = (rec["shape"], rec["condition"], int(rec["ref_vertices"]))
            try:
                stages = {st: StageMetrics(**m) for st, m in rec["stages"].items()}
            except (TypeError, AttributeError) as exc:
                raise InputError(f"bad stage metrics in a bench run record: {exc}") from exc
            merged.setdefault(key, {}).setdefault(int(rec["seed"]), stages)
        for key, by_seed in merged.items():
            order = sorted(by_seed)
            self.cache[key] = [by_seed[i] for i in order]
            self.seed_ids[key] = order

    def records(self) -> list[dict]:
        """Every run as a JSON-ready record (what ``load`` reads back)."""
        return [
            {
                "shape": k[0],
                "condition": k[1],
                "ref_vertices": k[2],
                "seed": seed,
                "stages": {st: asdict(m) for st, m in run.items()},
            }
            for k, rs in self.cache.items()
            for seed, run in zip(self.seed_ids[k], rs, strict=True)
        ]


def _progress(task: str, done: int, total: int) -> None:
    if done == total or done % max(1, total // 4) == 0:
        log.info("    %s %d/%d", task, done, total)


def _stat(runs: Runs, stage: str, attr: str = "pm", digits: int = 2) -> str:
    values = [getattr(r[stage], attr) for r in runs if stage in r]
    return bd.mean_std([v for v in values if v is not None], digits)


def _aligned_label(shape: bd.Shape) -> str:
    """Row label of a shape scored against ``Shape.aligned_truth_vertices``."""
    return f"{bd.LABELS[shape.name]}, cloud's cube"


def _paper1(name: str, n: int, stage: str) -> str:
    """The paper's Experiment 1 cell: Table 1 at 36,002 vertices, Table 4's fine at 2,562."""
    paper = bd.PAPER_TABLE1.get(name, (None,) * 3)[STAGES.index(stage)] if n == 36002 else None
    if n == 2562 and stage == "fine":
        paper = bd.PAPER_TABLE4_CLEAN.get(name)
    return bd.paper_cell(paper)


def _si(runs: Runs, stage: str) -> str:
    counts = [r[stage].self_intersections for r in runs if stage in r]
    if not counts or min(counts) < 0:
        return "—"
    return f"{np.mean(counts):.0f}" if len(set(counts)) == 1 else f"{min(counts)}–{max(counts)}"


def noisy(shape: bd.Shape, delta: float, sigma: float, data_seed: int) -> np.ndarray:
    """The shape's input cloud with the paper's noise, fixed by the data seed."""
    return bd.add_uniform_noise(
        shape.points, delta, sigma, bd.data_rng(data_seed, shape.name, delta, sigma)
    )


def _cond(delta: float, sigma: float) -> str:
    return f"noise {delta:g}% {sigma:g}mm"


HEAD1 = ("Shape", "Stage", "PM (mm)", "paper", "mesh→truth", "truth→mesh", "seconds", "self-int.",
         "input→truth")
NOTES1 = (
    "paper: Table 1 (36,002 vertices, beta and tau_e tuned per object); at 2,562 vertices only "
    "the fine value exists (Table 4).",
    "input→truth: mean distance of the input points to the ground truth. A mesh that reproduced "
    "the input's surface exactly would score about this; the authors' box cloud lies on a cube "
    "moved 0.235 mm from the truth's, and that cube itself has PM 0.12 mm to the truth.",
    "self-int.: intersecting triangle pairs (range over seeds when they differ).",
    "Box, cloud's cube: the same meshes scored against the cube the authors' cloud lies on "
    "(fitted to it: side 99.99 mm, centre 0.235 mm from the origin), which the paper's figures "
    "imply was its truth: the cube at the origin scores 0.12 mm against that cube.",
)
NOTES2 = (
    "The paper gives this grid only as a figure (Fig. 13, no numbers); its Table 4 has "
    "δ=40 % σ=3 mm at 2,562 vertices: rabbit 0.56, Max Planck 0.58, box 1.21 mm.",
    "Noise: δ % of the points (seeded) get U[-σ, σ] mm per coordinate.",
    "Box, cloud's cube: the same meshes against the cube the authors' cloud lies on (see "
    "Experiment 1).",
)
HEAD3 = ("Ref. vertices", *STAGES, "paper iMG", "paper scanned mesh", "points→cube", "self-int.")
NOTES3 = (
    f"Input: {bd.SCAN_BOX}; paper: Table 3 (36,002 vertices).",
    "points→cube: mean distance of the scan's points to the cube (the file has no "
    "triangles, so the scanned mesh's own PM cannot be recomputed).",
)
NOTES4 = (
    "Box, cloud's cube: the same meshes against the cube the authors' cloud lies on (see "
    "Experiment 1).",
    "paper: Table 4 (iMG column). The authors' noised box file does not follow the paper's "
    "uniform noise (about 26 % of points moved, std about 3 mm); shown for reference.",
)


def experiment1(r: Runner, shapes: Sequence[bd.Shape], sizes: Sequence[int]) -> list[bd.Section]:
    out = []
    floor = {s.name: metrics.point_to_mesh(s.points, s.truth_vertices, s.truth_faces).mean()
             for s in shapes}
    for n in sizes:
        rows = []
        for s in shapes:
            runs = r.run(s, CLEAN, s.points, n)
            for i, st in enumerate(STAGES):
                label = bd.LABELS[s.name] if i == 0 else ""
                stats = [_stat(runs, st, a) for a in ("mesh_to_truth", "truth_to_mesh")]
                seconds = _stat(runs, st, "seconds", 1)
                row = (label, st, _stat(runs, st), _paper1(s.name, n, st), *stats, seconds)
                rows.append((*row, _si(runs, st), f"{floor[s.name]:.2f}" if i == 0 else ""))
            if s.aligned_truth_vertices is not None:
                for i, st in enumerate(STAGES):
                    label = _aligned_label(s) if i == 0 else ""
                    rows.append((label, st, _stat(runs, st, "pm_aligned"),
                                 _paper1(s.name, n, st), *("",) * 5))
        title = f"Experiment 1: clean simulation data, {n:,} reference vertices"
        out.append(bd.Section(title, HEAD1, tuple(rows), NOTES1))
    return out


def experiment2(
    r: Runner, shapes: Sequence[bd.Shape], sizes: Sequence[int], data_seed: int
) -> list[bd.Section]:
    out = []
    heads = ("Shape", "clean", *(f"δ={d:g}% σ={sg:g}" for d, sg in bd.NOISE_GRID))
    for n in sizes:
        rows = []
        for s in shapes:
            runs = [r.run(s, CLEAN, s.points, n)]
            runs += [
                r.run(s, _cond(d, sg), noisy(s, d, sg, data_seed), n) for d, sg in bd.NOISE_GRID
            ]
            rows.append((bd.LABELS[s.name], *(_stat(x, "fine") for x in runs)))
            if s.aligned_truth_vertices is not None:
                rows.append((_aligned_label(s), *(_stat(x, "fine", "pm_aligned") for x in runs)))
        title = f"Experiment 2: noisy simulation data, fine PM (mm), {n:,} reference vertices"
        out.append(bd.Section(title, heads, tuple(rows), NOTES2))
    return out


def experiment3(r: Runner, data_dir: Path | None, sizes: Sequence[int]) -> list[bd.Section]:
    title = "Experiment 3: iPhone 11 TrueDepth scan of the printed box vs the 100 mm cube"
    scan = bd.load_scan_box(data_dir)
    if scan is None:
        return [bd.Section(title, notes=(f"skipped: {bd.SCAN_BOX} not found under {data_dir}",))]
    dist = metrics.point_to_mesh(scan.points, scan.truth_vertices, scan.truth_faces)
    paper = (
        bd.paper_cell(bd.PAPER_TABLE3_BOX["img"]),
        bd.paper_cell(bd.PAPER_TABLE3_BOX["scanned_mesh"]),
    )
    rows = []
    for n in sizes:
        runs = r.run(scan, "iphone scan", scan.points, n)
        pms = tuple(_stat(runs, st) for st in STAGES)
        rows.append((f"{n:,}", *pms, *paper, f"{dist.mean():.2f}", _si(runs, "fine")))
    return [bd.Section(title, HEAD3, tuple(rows), NOTES3)]


def experiment4(
    r: Runner, shapes: Sequence[bd.Shape], data_dir: Path | None, data_seed: int
) -> list[bd.Section]:
    n, (d, sg) = 2562, bd.TABLE4_NOISE
    rows = []
    for s in shapes:
        clean = _stat(r.run(s, CLEAN, s.points, n), "fine")
        dirty = _stat(r.run(s, _cond(d, sg), noisy(s, d, sg, data_seed), n), "fine")
        paper = [
            bd.paper_cell(t.get(s.name)) for t in (bd.PAPER_TABLE4_CLEAN, bd.PAPER_TABLE4_NOISY)
        ]
        rows.append((bd.LABELS[s.name], clean, paper[0], dirty, paper[1]))
        if s.aligned_truth_vertices is not None:
            aligned = [
                _stat(r.run(s, c, pts, n), "fine", "pm_aligned")
                for c, pts in ((CLEAN, s.points), (_cond(d, sg), noisy(s, d, sg, data_seed)))
            ]
            rows.append((_aligned_label(s), aligned[0], paper[0], aligned[1], paper[1]))
    authors = bd.load_authors_noisy_box(data_dir)
    box = next((s for s in shapes if s.name == "box"), None)
    if authors is not None and box is not None:
        runs = r.run(box, "authors' noised file", authors, n)
        rows.append(("Box (authors' noised file)", "", "", _stat(runs, "fine"), ""))
    heads = ("Shape", "clean", "paper", f"noise δ={d:g}% σ={sg:g} mm", "paper")
    title = "Experiment 4: iMG at 2,562 reference vertices, fine-stage PM (mm)"
    return [bd.Section(title, heads, tuple(rows), NOTES4)]


def timing(r: Runner, sizes: Sequence[int], epoch_scale: float) -> bd.Section:
    rows, totals = [], {}
    for n in sizes:
        runs = [
            run for (_, cond, v), rs in r.cache.items() if cond == CLEAN and v == n for run in rs
        ]
        if not runs:
            continue
        sec = {st: float(np.mean([run[st].seconds for run in runs])) for st in STAGES}
        totals[n] = sec
        gc, allt = sec["global"] + sec["coarse"], sum(sec.values())
        rows.append(
            (
                f"{n:,}",
                *(f"{sec[st]:.1f}" for st in STAGES),
                f"{gc:.1f}",
                f"{allt:.1f}",
                str(len(runs)),
            )
        )
    notes = [
        "Mean seconds per stage over the clean Experiment 1 runs (all shapes and seeds). "
        "Issue targets at 2,562 vertices, 2,500 points, 2-core CPU: global + coarse < 90 s, "
        "all three < 180 s."
    ]
    if epoch_scale != 1.0:
        notes.append(f"Epochs scaled by {epoch_scale:g}: not comparable with the targets.")
    if len(totals) >= 2:
        lo, hi = min(totals), max(totals)
        growth = ", ".join(
            f"{st} x{totals[hi][st] / totals[lo][st]:.1f} "
            f"(~V^{np.log(totals[hi][st] / totals[lo][st]) / np.log(hi / lo):.2f})"
            for st in STAGES
            if totals[lo][st] > 0
        )
        notes.append(f"From {lo:,} to {hi:,} vertices (x{hi / lo:.1f}): {growth}.")
    return bd.Section(
        "Timing: seconds per stage",
        ("Ref. vertices", *STAGES, "global+coarse", "total", "runs"),
        tuple(rows),
        tuple(notes),
    )


HEAD_FLOOR = ("Shape", "truth V", "truth edge", "from the input points", "from all truth vertices",
              "Loop subdivision of the truth", "cloud's cube")
NOTES_FLOOR = (
    "Floors (img_core.bench.floor): the truth's own triangles, split in four twice, moved onto the "
    "weighted local quadrics that fine mapping's final projection fits to a point set; PM "
    "distance (mm) to the truth. From the input points: what a mesh that follows the fine "
    "stage's surface scores with nothing else wrong (no web, fold or hole). From all truth "
    "vertices: the surface model's own floor.",
    "Loop subdivision: a smooth surface near all the truth's vertices; on a faceted truth "
    "(large triangles) it pays for the facets.",
    "cloud's cube: PM of the cube the authors' box cloud lies on against the cube at the origin, "
    "the box's floor against that truth.",
)


def floor_section(shapes: Sequence[bd.Shape]) -> bd.Section:
    """How close a smooth surface made from each shape's input points gets to its truth."""
    from img_core.bench import floor as bench_floor

    rows = []
    for s in shapes:
        log.info("floors: %s", s.name)
        fl = bench_floor.floors(s.points, s.truth_vertices, s.truth_faces)
        cube = "—"
        if s.aligned_truth_vertices is not None:
            pm = metrics.pm_distance(s.aligned_truth_vertices, s.truth_faces, s.truth_vertices,
                                     s.truth_faces)
            cube = f"{pm.value:.3f}"
        rows.append((bd.LABELS[s.name], f"{fl.truth_vertices:,}", f"{fl.truth_edge:.2f}",
                     f"{fl.from_points.value:.3f}", f"{fl.from_truth.value:.3f}",
                     f"{fl.loop:.3f}", cube))
    return bd.Section("Accuracy floors: what a smooth surface of the input points scores",
                      HEAD_FLOOR, tuple(rows), NOTES_FLOOR)


def sinkhorn_section() -> bd.Section:
    title = "Sinkhorn matching: speed and quality"
    try:
        from img_core.bench import sinkhorn as bench_sinkhorn
    except ImportError as exc:
        return bd.Section(title, notes=(f"skipped: {exc}",))
    return bd.Section(title, text=bench_sinkhorn.run())


def _ints(text: str) -> list[int]:
    return [int(t) for t in text.split(",") if t.strip()]


def _precision_info(precision: str, device: str) -> str:
    """The machine table's precision row: float32, or the low type and where it applies."""
    name = precision_name(resolve_precision(precision, torch.device(device)))
    return name if name == "float32" else f"{name} hidden layers in training"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m img_core.bench",
                                description=__doc__.split("\n")[0])
    p.add_argument("--experiments", default="1,2,3,4",
                   help="comma list of 1,2,3,4, or none (e.g. with --floors)")
    p.add_argument("--ref-vertices", default="2562,36002", help="reference sizes (10 n^2 + 2)")
    p.add_argument("--seeds", type=int, default=5, help="iMG runs per case (seeds 0..S-1)")
    p.add_argument(
        "--first-seed", type=int, default=0, help="start the seeds here (seeds F..F+S-1)"
    )
    p.add_argument(
        "--load",
        type=Path,
        nargs="+",
        default=(),
        help="--json files of earlier runs: their cases are taken as done and merge by seed, "
        "so split runs (e.g. --first-seed 0 and 3) print as one table",
    )
    p.add_argument(
        "--shapes",
        default=None,
        help="comma list of rabbit,maxplanck,box,ellipsoid,roundbox (default: the "
        "paper's three, or the procedural two without the data folder)",
    )
    p.add_argument("--points", type=int, default=2500, help="input points taken from each truth")
    p.add_argument(
        "--data",
        type=Path,
        default=None,
        help=f"benchmark data folder (default ${bd.DATA_ENV} or ../shared/benchmarks)",
    )
    p.add_argument("--data-seed", type=int, default=0, help="seed of point reduction and noise")
    p.add_argument("--device", default="auto", help="auto, cpu or cuda")
    p.add_argument("--precision", default="auto", choices=PRECISIONS,
                   help="hidden layers' arithmetic in training (ImgConfig.precision)")
    p.add_argument(
        "--quick",
        action="store_true",
        help="smoke test: 1 seed, 2,562 vertices, epochs x0.1 (unless --epoch-scale)",
    )
    p.add_argument("--epoch-scale", type=float, default=None, help="multiply every stage's epochs")
    p.add_argument("--no-self-intersections", action="store_true", help="skip that count")
    p.add_argument("--sinkhorn", action="store_true", help="add the Sinkhorn timing table")
    p.add_argument("--floors", action="store_true",
                   help="add the accuracy floors table (img_core.bench.floor; no iMG runs)")
    p.add_argument("--all", action="store_true",
                   help="experiments 1-4, the Sinkhorn and the floors tables")
    p.add_argument("--markdown", action="store_true", help="GitHub tables on stdout")
    p.add_argument("--out", type=Path, default=None, help="also write the markdown report here")
    p.add_argument("--json", type=Path, default=None, help="write every run's metrics here")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging of img_core")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.getLogger("img_core").setLevel(logging.DEBUG if args.verbose else logging.INFO)
    logging.basicConfig(
        level=logging.INFO,
        stream=sys.stderr,
        format="%(asctime)s %(message)s",
        datefmt="%H:%M:%S",
    )
    retain_freed_memory()  # as img-capture does (img_core.training.runtime)
    try:
        return _main(args)
    except ImgError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1


def _main(args: argparse.Namespace) -> int:
    exps = ({1, 2, 3, 4} if args.all else
            set() if args.experiments.strip() in ("", "none") else set(_ints(args.experiments)))
    sizes = [2562] if args.quick else _ints(args.ref_vertices)
    seeds = 1 if args.quick else args.seeds
    if seeds < 1 or args.first_seed < 0:
        raise InputError(f"--seeds must be >= 1 and --first-seed >= 0, got {seeds} and "
                         f"{args.first_seed}")
    scale = args.epoch_scale if args.epoch_scale is not None else (0.1 if args.quick else 1.0)
    data_dir = args.data or bd.default_data_dir()
    have_data = bd.has_paper_data(data_dir)
    if not have_data:
        log.warning("benchmark data not found under %s: using procedural shapes", data_dir)
    names = (
        [t.strip() for t in args.shapes.split(",") if t.strip()]
        if args.shapes
        else list(bd.PAPER_SHAPES if have_data else bd.PROCEDURAL_SHAPES)
    )
    shapes = [bd.load_shape(nm, data_dir, args.points, args.data_seed) for nm in names]
    for s in shapes:
        ext = np.ptp(s.truth_vertices, axis=0)
        log.info(
            "%s: %d points, truth %d V (%.1f x %.1f x %.1f mm) from %s",
            s.name,
            len(s.points),
            len(s.truth_vertices),
            *ext,
            s.source,
        )
    device = str(resolve_device(args.device))
    config = scaled_epochs(replace(ImgConfig(), precision=args.precision), scale)
    runner = Runner(config, seeds, device, not args.no_self_intersections, args.first_seed)
    runner.load([rec for path in args.load for rec in _read_records(path)])

    sections: list[bd.Section] = []
    if 1 in exps:
        sections += experiment1(runner, shapes, sizes)
    if 2 in exps:
        sections += experiment2(runner, shapes, sizes, args.data_seed)
    if 3 in exps:
        sections += experiment3(runner, data_dir, sizes)
    if 4 in exps:
        sections += experiment4(runner, shapes, data_dir, args.data_seed)
    if any(cond == CLEAN for _, cond, _ in runner.cache):
        sections.append(timing(runner, sizes, scale))
    if args.sinkhorn or args.all:
        sections.append(sinkhorn_section())
    if args.floors or args.all:
        sections.append(floor_section(shapes))

    info = bd.machine_info(device)
    info.update(
        {
            "seeds": _seed_summary(runner),
            "epoch scale": f"{scale:g}",
            "precision": _precision_info(config.precision, device),
            "input points": f"{args.points} per shape (farthest-point subset of the truth's "
            "vertices); box and scan: the authors' clouds",
            "data": str(data_dir) if have_data else "procedural shapes (data not found)",
        }
    )
    print(bd.render(sections, info, args.markdown), end="")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(bd.render(sections, info, markdown=True))
        log.info("wrote %s", args.out)
    if args.json:
        from img_core.io import write_json

        write_json(args.json, runner.records())
    return 0


def _span(ids: list[int]) -> str:
    """[0, 1, 2] -> "0-2"; [0, 2] -> "0,2"."""
    if ids == list(range(ids[0], ids[-1] + 1)):
        return f"{ids[0]}-{ids[-1]}" if len(ids) > 1 else str(ids[0])
    return ",".join(map(str, ids))


def _seed_summary(runner: Runner) -> str:
    """The seeds behind the tables: the commonest span first, e.g. "0-4 (2 cases: 0-2)"."""
    counts: dict[str, int] = {}
    for key in runner.used:
        span = _span(runner.seed_ids[key])
        counts[span] = counts.get(span, 0) + 1
    if not counts:
        return "none"
    ranked = sorted(counts, key=lambda k: (-counts[k], k))
    rest = ", ".join(f"{counts[k]} case{'s' * (counts[k] > 1)}: {k}" for k in ranked[1:])
    return ranked[0] + (f" ({rest})" if rest else "")


def _read_records(path: Path) -> list[dict]:
    try:
        records = json.loads(path.read_text())
        if not isinstance(records, list) or not all(
            {"shape", "condition", "ref_vertices", "seed", "stages"} <= set(r) for r in records
        ):
            raise ValueError("not a list of bench run records")
        return records
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot load bench runs from {path}: {exc}") from exc


if __name__ == "__main__":
    sys.exit(main())
