"""``skelgen4d bench ...``: the benchmarks, which print figures (never timed assertions)."""

from __future__ import annotations

import json

import click

from .cli_common import _emit, _flow_server


@click.group()
def bench() -> None:
    """Benchmarks that print figures (never timed assertions)."""


@bench.command("ingest")
@click.option("--vertices", type=int, default=30000, show_default=True)
@click.option("--joints", type=int, default=60, show_default=True)
@click.option("--frames", type=int, default=24, show_default=True)
@click.option("--zoo-count", type=int, default=5, show_default=True)
@click.option("--repeat", type=int, default=3, show_default=True)
@click.option("--json", "as_json", is_flag=True)
def bench_ingest_command(vertices, joints, frames, zoo_count, repeat, as_json) -> None:
    """Ingest time of a large skinned GLB (one core) and of the whole zoo."""
    from ..tasks.bench import bench_ingest

    figures = bench_ingest(vertices=vertices, joints=joints, frames=frames, zoo_count=zoo_count, repeat=repeat)
    human = "\n".join(f"{k}: {v}" for k, v in figures.items())
    _emit(figures, as_json, human)


@bench.command("fit")
@click.argument("sources", nargs=-1)
@click.option(
    "--solvers", default="fast,adam-paper", show_default=True, help="Comma-separated: fast, adam-paper, lstsq, anneal."
)
@click.option("--large", is_flag=True, help="Add a 20k-vertex, 64-joint, 100-frame zoo sequence (fast solver only).")
@click.option("--device", type=click.Choice(["cpu", "cuda", "auto"]), default="cpu", show_default=True)
@click.option("--rig", type=click.Choice(["source", "geometric", "motion"]), default="source", show_default=True)
@click.option("--max-frames", type=int, default=None, help="Fit only each input's first N frames.")
@click.option("--json", "as_json", is_flag=True)
def bench_fit_command(sources, solvers, large, device, rig, max_frames, as_json) -> None:
    """Fitting solvers side by side: seconds, frames/s, MSE and speed-up against adam-paper."""
    from ..tasks.bench import bench_fit

    figures = bench_fit(
        list(sources),
        [s.strip() for s in solvers.split(",") if s.strip()],
        large=large,
        device=device,
        rig=rig,
        max_frames=max_frames,
    )
    lines = [f"{'input':<36} {'solver':<11} {'frames':>6} {'seconds':>9} {'frames/s':>9} {'mse':>10} {'x adam':>7}"]
    for r in figures["results"]:
        lines.append(
            f"{r['input']:<36} {r['solver']:<11} {r['frames']:>6} {r['seconds']:>9.3f} "
            f"{r['frames_per_second']:>9.1f} {r['mse']:>10.2e} {r['speedup_vs_adam_paper'] or '':>7}"
        )
    _emit(figures, as_json, "\n".join(lines))


@bench.command("dataset")
@click.argument("sources", nargs=-1)
@click.option("--sequences", type=int, default=1000, show_default=True, help="Zoo sequences (without SOURCES).")
@click.option("--workers", type=int, default=2, show_default=True)
@click.option("--frames", type=int, default=24, show_default=True)
@click.option(
    "--rig",
    type=click.Choice(["geometric", "motion", "source"]),
    default=None,
    help="Rig method (default: geometric for SOURCES, as 'dataset run'; source for the zoo).",
)
@click.option("--windows", type=click.Choice(["all", "first"]), default="all", show_default=True)
@click.option(
    "--repeat",
    type=int,
    default=None,
    help="With SOURCES: run every sequence this often and keep its best time [default: 3]. Without: "
    "alternate the plain loop and the 1-worker flow this often; the best of each is compared [default: 1].",
)
@click.option("--keep", type=click.Path(file_okay=False), default=None, help="Keep the bench folder here.")
@click.option("--json", "as_json", is_flag=True)
def bench_dataset_command(sources, sequences, workers, frames, rig, windows, repeat, keep, as_json) -> None:
    """With SOURCES: the stages over real files (seconds per file, slowest sequence vs the median per
    1,000 vertices). Without: the dataset flow on a zoo of N sequences (plain loop vs flow, cached re-run)."""
    if sources:
        from ..tasks.bench import bench_dataset_files

        figures = bench_dataset_files(
            list(sources), rig=rig or "geometric", frames=frames, windows=windows, repeat=repeat or 3
        )
        lines = [f"{'file':<28} {'seqs':>5} {'ok':>4} {'verts':>7} {'joints':>6} {'seconds':>8}"]
        lines += [
            f"{name:<28} {f['sequences']:>5} {f['succeeded']:>4} {f['vertices']:>7} {f['joints']:>6} "
            f"{f['seconds']:>8.2f}"
            for name, f in figures["files"].items()
        ]
        lines += [
            f"median {figures[f'median_seconds_per_1k{suffix}_vertices']} s per 1k{label} vertices; slowest "
            f"{figures[f'slowest{suffix}'] or '-'}: {figures[f'slowest_vs_median{suffix}']}x the median"
            for suffix, label in (("", ""), ("_distinct", " distinct"))
        ]
        _emit(figures, as_json, "\n".join(lines))
        return
    from .benchmarks import bench_dataset

    with _flow_server():
        figures = bench_dataset(
            sequences=sequences, workers=workers, frames=frames, keep=keep, repeat=repeat or 1, rig=rig or "source"
        )
    _emit(figures, as_json, json.dumps(figures, indent=1))


@bench.command("rig")
@click.option("--methods", default="geometric,motion,source", show_default=True)
@click.option("--json", "as_json", is_flag=True)
def bench_rig_command(methods, as_json) -> None:
    """Rig quality: the stage-1 MSE each method's rig allows, per asset; and rigging a 50k mesh."""
    from ..tasks.bench import bench_rig

    figures = bench_rig([m.strip() for m in methods.split(",")])
    lines = [f"{'input':<22} {'method':<10} {'joints':>6} {'valid':>6} {'rig s':>7} {'fit s':>7} {'mse':>10}"]
    lines += [
        f"{r['input']:<22} {r['method']:<10} {r['joints']:>6} {r['valid']!s:>6} {r['rig_seconds']:>7.2f} "
        f"{r['fit_seconds']:>7.2f} {r['mse']:>10.2e}"
        for r in figures["results"]
    ]
    lines.append(
        f"geometric rig of a {figures['geometric_large']['vertices']}-vertex mesh: "
        f"{figures['geometric_large']['seconds']} s"
    )
    _emit(figures, as_json, "\n".join(lines))


# Put on the ``skelgen4d`` group by :mod:`.cli`.
COMMANDS = [
    bench,
]
