"""The ``navsds`` command line. Subcommands grow with the library; each is a thin layer over a
library function, so anything the CLI does a notebook can do too.

Exit codes: 0 done, every data file read; 2 an error (bad usage or settings, a path that does not
exist, a file no reader recognises or that fails to read), named on stderr; 3 done, but
``--skip-bad`` skipped files that failed to read (listed in the output); 130 interrupted (Ctrl-C):
every file written so far is whole, and ``--resume`` continues a ``table1`` or ``ethucy`` run."""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import os
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path

from tqdm import tqdm

from navsds.datasets.errors import DataError
from navsds.datasets.ethucy import SCENES as ETHUCY_SCENES
from navsds.datasets.sources import FORMATS, SourceReport, iter_scenes
from navsds.datasets.summary import format_summary, summarize
from navsds.datasets.synthetic import generate_scene
from navsds.datasets.types import Scene

#: The exit codes (see the module docstring).
EXIT_OK, EXIT_ERROR, EXIT_SKIPPED, EXIT_INTERRUPTED = 0, 2, 3, 130


def _synthetic(num: int, seed: int) -> Iterator[Scene]:
    for i in range(num):
        yield generate_scene(i, seed)


def _read(paths: Sequence[str], format: str, skip_bad: bool, report: SourceReport) -> list[Scene]:
    """The scenes under ``paths`` behind a progress bar (on stderr, hidden when it is no terminal)."""
    scenes = iter_scenes(paths, format, skip_bad=skip_bad, report=report)
    return list(tqdm(scenes, desc="reading scenes", unit="scene", disable=None, leave=False))


def _done(report: SourceReport | None) -> int:
    """The exit code of a finished command: whether ``--skip-bad`` skipped files."""
    if report is not None and report.bad:
        print(f"navsds: skipped {len(report.bad)} unreadable file(s), listed above (--skip-bad)", file=sys.stderr)
        return EXIT_SKIPPED
    return EXIT_OK


def _data_summary(args: argparse.Namespace) -> int:
    report = None
    if args.paths:
        report = SourceReport()
        scenes: Iterator[Scene] = iter_scenes(args.paths, args.format, skip_bad=args.skip_bad, report=report)
        title = " ".join(args.paths)
    else:
        scenes = _synthetic(args.scenes, args.seed)
        title = f"synthetic scenes (seed {args.seed})"
    # The bar goes to stderr and hides itself when stderr is not a terminal (CI, pipes).
    summary = summarize(tqdm(scenes, desc="reading scenes", unit="scene", disable=None, leave=False), report)
    if args.json:
        print(json.dumps(summary))
    else:
        print(format_summary(summary, title))
    return _done(report)


def _format_confusion(result: dict, title: str) -> str:
    lines = [
        title,
        f"visibility {result['visibility']}, max range {result['max_range']:g} m, criterion {result['criterion']}",
        "positive = hidden (model: hidden by the other vehicles; lidar: num_interior_pts == 0)",
        "",
        "                 lidar hidden  lidar seen",
        f"model hidden     {result['tp']:>12}  {result['fp']:>10}",
        f"model visible    {result['fn']:>12}  {result['tn']:>10}",
        "",
        f"boxes {result['n_boxes']}, accuracy {result['accuracy']:.3f}, "
        f"balanced accuracy {result['balanced_accuracy']:.3f}",
        "",
        f"{'range (m)':<12}{'boxes':>7}{'tp':>6}{'fp':>6}{'tn':>6}{'fn':>6}{'acc':>7}{'bal':>7}",
    ]
    for row in result["by_range"]:
        lines.append(
            f"{row['min']:>4g}-{row['max']:<7g}{row['n_boxes']:>7}{row['tp']:>6}{row['fp']:>6}{row['tn']:>6}"
            f"{row['fn']:>6}{row['accuracy']:>7.3f}{row['balanced_accuracy']:>7.3f}"
        )
    for cat, row in result["by_category"].items():
        lines.append(
            f"{cat:<12}{row['n_boxes']:>7}{row['tp']:>6}{row['fp']:>6}{row['tn']:>6}"
            f"{row['fn']:>6}{row['accuracy']:>7.3f}{row['balanced_accuracy']:>7.3f}"
        )
    return "\n".join(lines)


#: ``--visibility`` choices: the visibility models of ``navsds.models.visibility`` by name.
VISIBILITIES = ("polygons", "los")


def _visibility(name: str, reach: float | None):
    """The visibility model ``--visibility name`` selects; ``--reach`` (metres) is the polygons'."""
    from navsds.models.visibility import LineOfSight, OcclusionPolygons

    if name == "los":
        if reach is not None:
            raise ValueError("--reach applies to --visibility polygons only (line of sight hides a half-plane)")
        return LineOfSight()
    return OcclusionPolygons() if reach is None else OcclusionPolygons(reach)


def _occlusion_validate(args: argparse.Namespace) -> int:
    from navsds.evaluation.visibility_validation import validate_av2_path

    result = validate_av2_path(args.path, visibility=_visibility(args.visibility, args.reach),
                               max_range=args.max_range, criterion=args.criterion)
    print(json.dumps(result) if args.json else _format_confusion(result, args.path))
    return 0


def _occlusion_scan(args: argparse.Namespace) -> int:
    from navsds.evaluation.visibility_validation import scan_womd
    from navsds.models.visibility import OcclusionPolygons

    summaries = [scan.summary() for scan in scan_womd(args.path, OcclusionPolygons(args.reach))]
    if args.json:
        print(json.dumps(summaries))
        return 0
    header = f"{'scene':<20}{'peds':>6}{'hidden now':>12}{'visible later':>15}"
    print(f"{header}  cases (pedestrian <- occluders, from step)")
    for s in summaries:
        cases = "; ".join(
            f"{c['pedestrian']} <- {','.join(c['occluders'])} @{c['visible_from_step']}" for c in s["cases"]
        )
        print(f"{s['scene']:<20}{s['pedestrians']:>6}{s['hidden_now']:>12}{s['hidden_now_visible_later']:>15}  {cases}")
    return 0


def _table1(args: argparse.Namespace) -> int:
    import jax

    # full covariances over 90-step futures and the rSLDS's EM need float64 (float32 Cholesky fails)
    jax.config.update("jax_enable_x64", True)
    from navsds.datasets.synthetic import generate_scenes
    from navsds.evaluation.experiments.table1 import Table1Config, run_table1

    overrides = {"seed": args.seed, "vehicles": args.vehicles, "rslds_emissions": args.rslds_emissions}
    if args.models:
        overrides["models"] = tuple(args.models)
    if args.agent_types:
        overrides["agent_types"] = tuple(args.agent_types)
    config = Table1Config.quick(**overrides) if args.quick else Table1Config(**overrides)
    report = SourceReport() if args.data else None
    if args.data:
        scenes = _read(args.data, args.format, args.skip_bad, report)
        title = " ".join(args.data)
    else:
        scenes = generate_scenes(args.scenes, args.seed)
        title = f"{args.scenes} synthetic scenes (seed {args.seed})"
    test = None
    if args.test:
        test_report = SourceReport()
        test = _read(args.test, args.format, args.skip_bad, test_report)
        report = test_report if report is None else report.merge(test_report)
        title += " -> test " + " ".join(args.test)
    result = run_table1(scenes, args.out, config, test_scenes=test, title=title, data=report, resume=args.resume)
    print(Path(result.files[1]).read_text())
    print("wrote " + ", ".join(result.files))
    return _done(report)


def _ethucy(args: argparse.Namespace) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    from navsds.evaluation.experiments.ethucy_benchmark import ETHUCYConfig, run_ethucy

    overrides = {"seed": args.seed}
    if args.scenes:
        overrides["scenes"] = tuple(args.scenes)
    if args.models:
        overrides["models"] = tuple(args.models)
    config = ETHUCYConfig.quick(**overrides) if args.quick else ETHUCYConfig(**overrides)
    report = SourceReport()
    run_ethucy(args.data, args.out, config, skip_bad=args.skip_bad, report=report, resume=args.resume)
    print((Path(args.out) / "ethucy.md").read_text())
    print(f"wrote {os.path.join(args.out, 'ethucy.csv')}, {os.path.join(args.out, 'ethucy.md')}")
    return _done(report)


def _prior_exists(text: str) -> float | str:
    if text == "fit":
        return text
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a probability or 'fit', got {text!r}") from None
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"expected a probability in (0, 1), got {value}")
    return value


def _occlusion_run(args: argparse.Namespace) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    from navsds.evaluation.experiments.occlusion_benchmark import default_model, run_occlusion, synthetic_scenes

    model = default_model(args.num_objects, _visibility(args.visibility, None))
    if args.data:
        scenes = list(iter_scenes(args.data, args.format))
    else:
        scenes = synthetic_scenes(args.scenes, args.seed)
    run_occlusion(scenes, args.out, model=model, prior_exists=args.prior_exists)
    print((Path(args.out) / "occlusion.md").read_text())
    # the figures exist only where some scene had a revealed hidden pedestrian
    names = ["occlusion.csv", "occlusion.md", "slot_beliefs.png", "slot_beliefs.gif"]
    written = [os.path.join(args.out, n) for n in names if (Path(args.out) / n).exists()]
    print("wrote " + ", ".join(written))
    return 0


def _compare(args: argparse.Namespace) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)

    from navsds.datasets.synthetic import generate_scenes
    from navsds.evaluation.compare import (
        MODEL_MODULES,
        format_markdown,
        mixture_comparison_data,
        run_comparison,
        write_outputs,
    )

    scenes = list(iter_scenes(args.data, args.format)) if args.data else generate_scenes(args.scenes, args.seed)
    if args.model in MODEL_MODULES:
        # the model's own module turns scenes into its data: (train, test, builder options)
        module = importlib.import_module(MODEL_MODULES[args.model])
        train, test, options = module.comparison_data(scenes, seed=args.seed, agent_type=args.agent_type)
    else:
        train, test, options = mixture_comparison_data(
            scenes,
            seed=args.seed,
            agent_type=args.agent_type,
            model=args.model,
            num_components=args.components,
            step_stride=args.step_stride,
        )
    result = run_comparison(args.model, train, test, seed=args.seed, model_options=options)
    files = write_outputs(result, args.out)
    print(format_markdown(result))
    print("wrote " + ", ".join(str(f) for f in files.values()))
    return 0


def _skip_bad_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--skip-bad",
        action="store_true",
        help="skip data files that fail to read, and list them (exit code 3), instead of stopping at the first",
    )


def _resume_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue the interrupted run of the same settings in --out from the models it finished",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="navsds", description=__doc__)
    parser.add_argument(
        "-v",
        "--verbose",
        action="count",
        default=0,
        help="log progress details; twice (-vv): also every file passed over as not data, and why",
    )
    commands = parser.add_subparsers(dest="command", required=True)

    data = commands.add_parser("data", help="inspect data sets")
    data_commands = data.add_subparsers(dest="data_command", required=True)
    summary = data_commands.add_parser(
        "summary",
        help="count scenes, steps and agents per type",
        description="Count scenes, the time step, the steps and, per agent type, the agents and the "
        "tracks valid at every step. Without PATH: the embedded synthetic scene set.",
    )
    summary.add_argument("paths", nargs="*", metavar="PATH", help="files, folders or globs of scenes")
    summary.add_argument("--format", choices=FORMATS, default="auto", help="source format (default: detect)")
    summary.add_argument("--json", action="store_true", help="print one JSON object")
    _skip_bad_option(summary)
    summary.add_argument("--scenes", type=int, default=16, help="synthetic scenes when no PATH is given")
    summary.add_argument("--seed", type=int, default=0, help="synthetic seed when no PATH is given")
    summary.set_defaults(run=_data_summary)

    occlusion = commands.add_parser("occlusion", help="visibility checks on real data")
    occlusion_commands = occlusion.add_subparsers(dest="occlusion_command", required=True)
    validate = occlusion_commands.add_parser(
        "validate",
        help="a visibility model (occlusion polygons, line of sight) against AV2 lidar labels",
        description="For every annotated vehicle and pedestrian box of an Argoverse 2 sensor log within range, "
        "compare 'hidden from the ego by the other vehicles' (the visibility model) with the lidar label "
        "num_interior_pts == 0. Positive = hidden.",
    )
    validate.add_argument("path", metavar="PATH", help="an AV2 sensor log folder (or a folder of them)")
    validate.add_argument(
        "--visibility", choices=VISIBILITIES, default="polygons",
        help="occlusion polygons (default) or line of sight (the paper's eq. 2)",
    )
    validate.add_argument(
        "--reach", type=float, default=None, help="shadow length beyond the occluder, m (20; polygons only)"
    )
    validate.add_argument("--max-range", type=float, default=100.0, help="boxes within this distance, m (100)")
    validate.add_argument(
        "--criterion",
        choices=("all", "centre"),
        default="all",
        help="hidden = centre and 4 corners hidden (all) or the centre (centre)",
    )
    validate.add_argument("--json", action="store_true", help="print one JSON object")
    validate.set_defaults(run=_occlusion_validate)
    scan = occlusion_commands.add_parser(
        "scan",
        help="pedestrians hidden from the ego now that appear later",
        description="Per scene: pedestrians hidden from the ego (SDC) by vehicles at the current step that are "
        "visible at a later step, with their occluders.",
    )
    scan.add_argument("path", metavar="PATH", help="scenes (WOMD TFRecord / JSON, or any source with an ego)")
    scan.add_argument("--reach", type=float, default=20.0, help="shadow length beyond the occluder, m (20)")
    scan.add_argument("--json", action="store_true", help="print a JSON list")
    scan.set_defaults(run=_occlusion_scan)
    occ_run = occlusion_commands.add_parser(
        "run",
        help="the occlusion benchmark: PDA slots against occlusion-unaware and fixed-prior baselines",
        description="Hide every pedestrian the visibility model says the ego cannot see, filter each scene with the "
        "PDA slot model, and score existence (Brier, log loss), position at reveal, GOSPA, false-alarm mass and "
        "commit earliness against the truth. Without --data: synthetic scenes. Writes occlusion.md, occlusion.csv, "
        "and for the first scene where the filter catches a revealed hidden pedestrian (else the first with one) "
        "slot_beliefs.png (t = 0, 6, 24) and "
        "slot_beliefs.gif (every step).",
    )
    occ_run.add_argument("--data", nargs="+", metavar="PATH", help="scenes with an ego (WOMD, ScenarioNet, ...)")
    occ_run.add_argument("--format", choices=FORMATS, default="auto", help="source format (default: detect)")
    occ_run.add_argument("--out", default="occlusion", help="output folder (default ./occlusion)")
    occ_run.add_argument("--scenes", type=int, default=8, help="synthetic scenes without --data (8)")
    occ_run.add_argument(
        "--visibility", choices=VISIBILITIES, default="polygons",
        help="what the ego cannot see, for the sensor and the model: occlusion polygons (default, 20 m reach) or "
        "line of sight (the paper's eq. 2)",
    )
    occ_run.add_argument("--seed", type=int, default=0, help="synthetic seed (0)")
    occ_run.add_argument(
        "--num-objects",
        type=int,
        default=8,
        help="closest observed vehicles per step in the scene model (8; WOMD needs ~30)",
    )
    occ_run.add_argument(
        "--prior-exists",
        type=_prior_exists,
        default=None,
        metavar="P|fit",
        help="the slots' t = 0 existence prior: a probability, or 'fit': cross-fitted on the data, each half of "
        "the scenes with the slot occupancy rate of the other half (default: the model's, 0.5)",
    )
    occ_run.set_defaults(run=_occlusion_run)

    table1 = commands.add_parser(
        "table1",
        help="the paper's Table 1: GMM, cGMM and rSLDS variants on vehicles and pedestrians",
        description="Fit GMM, cGMM, rSLDS-ro, rSLDS, rSLDS-c10 and rSLDS-c50 on fully valid 9.1 s tracks "
        "(seeded 0.7 / 0.3 split, egocentric frames at the first step) and score ADE, NCE, FDE, NLL and 90 %% "
        "coverage on the paper's horizons and on a common one. Without --data: the embedded synthetic scenes.",
    )
    table1.add_argument("--data", nargs="+", metavar="PATH", help="training scenes (files, folders, globs)")
    table1.add_argument("--test", nargs="+", metavar="PATH", help="test on these scenes (train on all of --data)")
    table1.add_argument("--format", choices=FORMATS, default="auto", help="source format (default: detect)")
    table1.add_argument("--out", default="table1", help="output folder (default ./table1)")
    table1.add_argument("--seed", type=int, default=0, help="split and model seed (0)")
    table1.add_argument(
        "--quick",
        action="store_true",
        help="fewer components, iterations, samples and coverage draws (Table1Config.quick)",
    )
    table1.add_argument("--scenes", type=int, default=24, help="synthetic scenes without --data (24)")
    table1.add_argument(
        "--vehicles",
        choices=("all", "ego"),
        default="all",
        help="all fully valid vehicles, or each scene's ego only (the paper's WOMD set)",
    )
    table1.add_argument(
        "--rslds-emissions",
        choices=("observed", "latent"),
        default="observed",
        help="rSLDS over the measured state (recurrent ARHMM, exact EM) or a latent state",
    )
    table1.add_argument(
        "--models",
        nargs="+",
        choices=("GMM", "cGMM", "rSLDS-ro", "rSLDS", "rSLDS-c10", "rSLDS-c50"),
        help="a subset of the models (default all six)",
    )
    table1.add_argument(
        "--agent-types", nargs="+", choices=("vehicle", "pedestrian"), help="a subset of the agent types (default both)"
    )
    _skip_bad_option(table1)
    _resume_option(table1)
    table1.set_defaults(run=_table1)

    compare = commands.add_parser(
        "compare",
        help="compare inference algorithms (CAVI, MAP-EM, SVI guides, NUTS) on one model and data",
        description="Fit the model to future positions of one agent type with every algorithm it supports and "
        "report -ELBO against time and iterations, held-out log-likelihood, ADE, compile and run time, and arviz "
        "diagnostics (PSIS k-hat, LOO, r-hat, ESS). Writes compare_MODEL.csv, compare_MODEL.md and an "
        "ELBO-versus-time plot, compare_MODEL_elbo.png.",
    )
    compare.add_argument("--model", choices=("gmm", "cgmm", "rslds", "slots"), default="gmm")
    compare.add_argument("--data", nargs="+", metavar="PATH", help="scenes (default: synthetic)")
    compare.add_argument("--format", choices=FORMATS, default="auto", help="source format (default: detect)")
    compare.add_argument("--out", default="compare", help="output folder (default ./compare)")
    compare.add_argument("--scenes", type=int, default=12, help="synthetic scenes without --data (12)")
    compare.add_argument("--agent-type", choices=("vehicle", "pedestrian"), default="pedestrian")
    compare.add_argument("--components", type=int, default=3, help="mixture components (3)")
    compare.add_argument("--step-stride", type=int, default=10, help="model every n-th future step (10)")
    compare.add_argument("--seed", type=int, default=0)
    compare.set_defaults(run=_compare)

    ethucy = commands.add_parser(
        "ethucy",
        help="the ETH/UCY benchmark: CV, GMM, cGMM, rSLDS, 8 -> 12 steps, leave one scene out",
        description="Constant velocity, GMM, cGMM and rSLDS on the five leave-one-scene-out splits of ETH/UCY "
        "(8 observed, 12 predicted steps at 2.5 Hz): ADE / FDE of the most likely future and best of 20, NLL and "
        "90 %% coverage, per scene and averaged. Writes ethucy.csv and ethucy.md.",
    )
    default_root = os.path.join(os.environ.get("NAVSDS_DATA", os.path.join("..", "shared", "data")), "eth_ucy")
    ethucy.add_argument("--data", default=default_root, help=f"the ETH/UCY folder (default {default_root})")
    ethucy.add_argument("--out", default="ethucy", help="output folder (default ./ethucy)")
    ethucy.add_argument("--seed", type=int, default=0)
    ethucy.add_argument(
        "--scenes",
        nargs="+",
        choices=ETHUCY_SCENES,
        help="held-out scenes to run (default all five)",
    )
    ethucy.add_argument(
        "--quick",
        action="store_true",
        help="fewer components, iterations, samples and coverage draws, and a seeded subsample of the "
        "training windows (ETHUCYConfig.quick)",
    )
    ethucy.add_argument(
        "--models", nargs="+", choices=("CV", "GMM", "cGMM", "rSLDS"), help="a subset of the models (default all four)"
    )
    _skip_bad_option(ethucy)
    _resume_option(ethucy)
    ethucy.set_defaults(run=_ethucy)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(message)s")
    if args.verbose:
        # navsds's own details only: -vv would drown them in jax's and matplotlib's debug logs
        logging.getLogger("navsds").setLevel(logging.INFO if args.verbose == 1 else logging.DEBUG)
    try:
        return args.run(args)
    except (DataError, FileNotFoundError, ValueError) as exc:
        print(f"navsds: error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        resumable = " (rerun with --resume to continue)" if getattr(args, "resume", None) is not None else ""
        print(f"navsds: interrupted; the files written so far are complete{resumable}", file=sys.stderr)
        return EXIT_INTERRUPTED
