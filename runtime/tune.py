"""A placement measured on this machine: each graph timed on each provider and precision, the
fastest that keeps its bounds chosen, written next to the model as placement.json (the file and
its checks: `placement.py`).

    pointocc tune --model DIR --points SWEEP [SWEEP ...]  # writes DIR/placement.json
    pointocc infer --model DIR --points SWEEP --provider tuned [--precision bf16]

Why measured, not looked up: `PREFERRED` (`providers`) is one table from one machine, and which
provider wins a graph depends on the CPU, its matrix units, the provider's version and the
model. `measure` runs every graph of one or more real frames (the CPU pipeline's own
intermediate results) on every candidate placement, alternately so they see the same machine
state, and records its median time over all the frames and its largest difference from the CPU
provider; several sweeps tune for a mix, a graph whose cost grows with the points weighed by
all of them. It holds one session at a time, in a child process per graph, so tuning needs the
memory of the heaviest graph on its heaviest candidate, about the frame's own. `choose` ranks,
per run precision, the combinations of per-graph candidates by their frame time, each graph's
candidate being:

- exact where it runs fp32: max_rel against the CPU provider <= `EXACT_MAX_REL` (reduced
  precisions are judged by their labels end to end, `pointocc parity`, not per graph);
- faster than the CPU provider by `MIN_GAIN` (a smaller gain is timing noise; the CPU provider
  is the default and the reference);
- the same at one intra-op thread as at the thread count tuned for, bitwise
  (`THREADS_MAX_REL`), at every precision: the CPU provider is, and `pointocc parity` requires
  identical labels at 1 and 2 threads (a provider whose sums differ between thread counts moves
  labels: docs/performance.md).

`tune` then runs the fastest combination through the whole pipeline in a child process, twice
over the frames (a stream's steady state), and keeps it where its peak memory is at most
`max_extra_mb` above the CPU provider's everywhere, else measures the next: memory is measured,
not predicted, because a graph's own peak says little about the frame's, where the stages'
buffers and arenas overlap. The file records the machine and the model directory's manifest
hash, so that `load_tuned` refuses a placement nobody measured here.
"""

from __future__ import annotations

import itertools
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from .config import PLANES
from .io import write_atomic
from .model_dir import MANIFEST, ModelDir, sha256_file
from .placement import FORMAT, FORMAT_VERSION, PLACEMENT_FILE, machine_record, placement_name
from .providers import (
    PRECISIONS,
    PROVIDERS,
    Placement,
    ProviderError,
    check_available,
    check_precision,
    graph_forms,
)
from .session import GraphSession

#: A graph on another provider at fp32 must match the CPU provider's output to this, relative to
#: its largest value: the exact bound of the parity check (`pointocc parity`), which measures
#: the CPU provider itself within about 1e-6 of PyTorch.
EXACT_MAX_REL = 1e-4
#: A candidate's outputs at one intra-op thread against its outputs at the thread count tuned
#: for, max_rel: any difference can move a label (see the module doc), so none is allowed.
THREADS_MAX_REL = 0.0
#: Speed-up over the CPU provider a candidate needs to replace it: a smaller one is within the
#: spread of medians on a shared machine, and not worth a second provider's start-up.
MIN_GAIN = 1.05
#: Default bound, in MB, on how far a placement's frame may peak above the CPU provider's: with
#: every `occ` graph on OpenVINO fp32 the frame peaks 0.46 GB above it (0.65 GB in one
#: `pointocc infer`), past 3 GB; with the projector left on the CPU provider, below it.
MAX_EXTRA_MB = 256.0
#: Combinations `tune` measures the memory of, fastest first, before it keeps the CPU provider
#: everywhere.
MAX_TRIES = 4
#: Frames the memory measurement runs: from the second on, a stream's steady state.
MEMORY_FRAMES = 2


def max_rel(a: np.ndarray, b: np.ndarray) -> float:
    """max |a - b| / max |b| (0 when bitwise equal; b the reference)."""
    return float(np.abs(a - b).max() / max(float(np.abs(b).max()), 1e-30)) if b.size else 0.0


def frame_feeds(pipeline: Any, points: np.ndarray) -> dict[str, tuple[list[dict], int]]:
    """{graph: (the feeds of the calls timed, how many times they repeat per frame)} from one CPU
    run of the frame, of the graphs it runs: the projector, or every call of the split
    projector's graphs where the pipeline splits this sweep (`Pipeline.split_chunk`); every call
    of the grid head (their side rows differ), one call of the point head (its calls differ only
    in their queries)."""
    from .pipeline import projector_feed
    from .sampling import point_tables
    from .split import split_planes

    prepared = pipeline.prepare(points)
    chunk = pipeline.split_chunk(prepared.num_points)
    if chunk is None:
        feeds = {"projector": ([projector_feed(prepared)], 1)}
        planes = pipeline.sessions["projector"].run(feeds["projector"][0][0])
    else:
        recorded: dict[str, list[dict]] = {}

        def record(graph: str, feed: dict[str, np.ndarray]) -> list[np.ndarray]:
            recorded.setdefault(graph, []).append(feed)
            return pipeline.run_graph(graph, feed)

        planes = split_planes(record, prepared, pipeline.config, chunk)
        feeds = {graph: (calls, 1) for graph, calls in recorded.items()}
    feeds["backbone"] = ([dict(zip(PLANES, planes))], 1)
    backbone = pipeline.sessions["backbone"]
    tpv = dict(zip(backbone.contract.output_names, backbone.run(feeds["backbone"][0][0])))
    if pipeline.config.task == "occ":  # occupancy frames use the grid head only
        tables = tpv["tpv_hw"], tpv["grid_table"]
        feeds["grid_head"] = ([c.inputs(*tables) for c in pipeline.grid_chunks()], 1)
        return feeds
    chunk = pipeline.model.query_chunk
    tables = point_tables(prepared.queries[:chunk], pipeline.config)
    head = {**pipeline._feed("head", tpv), **tables}
    feeds["head"] = ([head], -(-len(prepared.queries) // chunk))
    return feeds


def candidates(providers: tuple[str, ...] | None = None) -> tuple[list[Placement], dict]:
    """(the placements to measure, the CPU provider's first; {"provider:precision": why it is
    left out}). `providers` None: every provider usable here, each left out with its reason;
    a provider named in `providers` that cannot run here raises ProviderError instead."""
    named = providers is not None
    out, skipped = [Placement("cpu", "fp32")], {}
    for provider in providers if named else PROVIDERS[1:]:
        if provider not in PROVIDERS:
            raise ProviderError(
                f"unknown provider {provider!r}; choose from {', '.join(PROVIDERS)}"
            )
        if provider == "cpu":
            continue
        try:
            check_available(provider)
        except ProviderError as err:
            if named:
                raise
            skipped[provider] = str(err)
            continue
        for precision in PRECISIONS[provider]:
            placement = Placement(provider, precision)
            try:
                check_precision(placement)
            except ProviderError as err:
                skipped[f"{provider}:{precision}"] = str(err)
                continue
            out.append(placement)
    return out, skipped


def measure(
    model_dir: str | Path,
    sweeps: np.ndarray | list[np.ndarray],
    placements: list[Placement],
    runs: int = 5,
    threads: int | None = None,
    log: Any = None,
    point_chunk: int | None = None,
) -> tuple[dict[str, dict[str, dict]], dict[str, float | None]]:
    """({graph: {"provider:precision": {median_ms, speedup, max_rel, form}}} for the frames of
    `sweeps` together, {"feeds" and each graph: the peak MB of the process that measured it});
    `placements[0]` is the reference (the CPU provider).

    A child process per sweep runs its frame through the CPU pipeline and saves each graph's
    calls; then a child per graph times its candidates on every sweep's calls (`time_graph`,
    one session open at a time). So no process holds more than one graph's calls and one
    session, and nothing one graph's sessions leave allocated is carried into the next's. A
    graph that only some sweeps run (the split projector's, on the sweeps it splits) is timed
    on theirs. `log`, if
    given, is called with a line as each graph starts; `point_chunk` is the pipeline's (None:
    split above `SPLIT_ABOVE` points)."""
    say = log or (lambda line: None)
    sweeps = as_sweeps(sweeps)
    names = json.dumps([placement_name(p) for p in placements])
    with tempfile.TemporaryDirectory(prefix="pointocc-tune-") as tmp:
        groups: dict[str, list[tuple[str, int]]] = {}  # {graph: [(calls file, repeat)] by sweep}
        feeds_mb: list[float | None] = []
        for i, points in enumerate(sweeps):
            cloud = Path(tmp) / f"points.{i}.npy"
            np.save(cloud, points)
            folder = Path(tmp) / str(i)
            folder.mkdir()
            args = [str(model_dir), str(cloud), str(folder), str(threads or 0)]
            feeds = _child("_feeds_probe", [*args, json.dumps(point_chunk)], "the graph inputs")
            feeds_mb.append(feeds["peak_mb"])
            for graph, repeat in feeds["repeat"].items():
                groups.setdefault(graph, []).append((str(folder / f"{graph}.npz"), repeat))
        peaks: dict[str, float | None] = {"feeds": _largest(feeds_mb)}
        doc: dict[str, dict[str, dict]] = {}
        for graph, group in groups.items():
            say(f"  {graph} ...")
            args = [str(model_dir), graph, json.dumps(group), names, str(runs), str(threads or 0)]
            timed = _child("_graph_probe", args, f"the {graph} graph")
            doc[graph], peaks[graph] = timed["row"], timed["peak_mb"]
    return doc, peaks


def as_sweeps(points: np.ndarray | list[np.ndarray]) -> list[np.ndarray]:
    """One sweep (an array) or several (a list of arrays), as a new list of sweeps."""
    return [points] if isinstance(points, np.ndarray) else list(points)


def _largest(values: list[float | None]) -> float | None:
    """The largest of `values`, None where any is None (not measured)."""
    return None if None in values else max(values)


def time_graph(
    model: ModelDir,
    graph: str,
    calls: list[dict[str, np.ndarray]],
    placements: list[Placement],
    runs: int,
    threads: int | None,
    repeat: int | list[int] = 1,
) -> dict[str, dict]:
    """{"provider:precision": {median_ms, speedup, max_rel, threads_rel, form}} of `graph` run
    on `calls` by each placement, `placements[0]` the reference (speedup: `round_speedup`
    against it). `repeat`: how many times each call stands for per frame (the point head's one
    call for all its chunks), one count for every call or one per call.

    Each of the `runs` rounds opens every candidate in turn, runs the calls once to warm it
    (its arenas and pools allocated), times a second pass and closes it: the candidates
    alternate, so they see the same machine state, and only one session is open at a time, so
    measuring takes no more memory than the heaviest candidate alone. The first round compares
    each candidate's outputs of the first call with the reference's (max_rel) and, after
    closing it, with its own at one intra-op thread (threads_rel; None where `threads` is 1)."""
    from .pipeline import ARENA

    weights = [repeat] * len(calls) if isinstance(repeat, int) else list(repeat)
    if len(weights) != len(calls):
        raise ValueError(f"{len(weights)} repeat counts for {len(calls)} calls")
    forms = {placement_name(p): graph_forms({graph: p}, model.forms).get(graph) for p in placements}
    times: dict[str, list[float]] = {placement_name(p): [] for p in placements}
    rel: dict[str, float] = {}
    threads_rel: dict[str, float | None] = {}
    ref: list[np.ndarray] | None = None

    def open_session(p: Placement, n: int | None) -> GraphSession:
        path = model.graph_path(graph, forms[placement_name(p)])
        return GraphSession(path, model.contracts[graph], n, p, ARENA[graph])

    for _ in range(runs):
        for p in placements:
            k = placement_name(p)
            session = open_session(p, threads)
            warm = [session.run(f) for f in calls][0]  # the warm-up pass
            # the first round's, copied: onnxruntime's outputs can hold the session's arena
            first = [a.copy() for a in warm] if k not in rel else None
            del warm
            total = 0.0
            for f, weight in zip(calls, weights):
                t0 = time.perf_counter()
                session.run(f)
                total += (time.perf_counter() - t0) * 1e3 * weight
            times[k].append(total)
            del session
            if first is not None:
                ref = first if ref is None else ref
                rel[k] = max(max_rel(a, b) for a, b in zip(first, ref))
                one = None if threads == 1 else open_session(p, 1)
                threads_rel[k] = None if one is None else _one_thread_rel(one, calls[0], first)
                del one
            del first
    row = {
        k: {"median_ms": statistics.median(t), "max_rel": rel[k], "threads_rel": threads_rel[k],
            "form": forms[k]}
        for k, t in times.items()
    }  # fmt: skip
    for k in row:
        row[k]["speedup"] = round_speedup(times[placement_name(placements[0])], times[k])
    return row


def round_speedup(reference: list[float], candidate: list[float]) -> float:
    """The median over rounds of the reference's time divided by the candidate's in the same
    round: a shared machine's speed drifts by tens of percent within minutes, which a ratio of
    the two medians takes in and a ratio within one round, both timed back to back, does not."""
    return statistics.median(r / c for r, c in zip(reference, candidate, strict=True))


def _one_thread_rel(session: GraphSession, feed: dict, outputs: list[np.ndarray]) -> float:
    """max_rel of `session`'s outputs of `feed` against `outputs`."""
    return max(max_rel(a, b) for a, b in zip(session.run(feed), outputs))


def _save_calls(path: Path, calls: list[dict[str, np.ndarray]]) -> None:
    np.savez(path, **{f"{i}/{name}": v for i, call in enumerate(calls) for name, v in call.items()})


def _load_calls(path: str | Path) -> list[dict[str, np.ndarray]]:
    calls: dict[int, dict[str, np.ndarray]] = {}
    with np.load(path) as saved:
        for key in saved.files:
            i, name = key.split("/", 1)
            calls.setdefault(int(i), {})[name] = saved[key]
    return [calls[i] for i in sorted(calls)]


def _feeds_probe(model_dir: str, points: str, folder: str, threads: str, point_chunk: str) -> None:
    """A child of `measure`: saves each graph's calls of the frame to FOLDER/GRAPH.npz; prints
    {"repeat": {graph: how many times its calls stand for per frame}, "peak_mb"}."""
    from .pipeline import Pipeline

    pipeline = Pipeline.from_dir(
        model_dir, int(threads) or None, verify=False, point_chunk=json.loads(point_chunk)
    )
    feeds = frame_feeds(pipeline, np.load(points))
    for graph, (calls, _) in feeds.items():
        _save_calls(Path(folder) / f"{graph}.npz", calls)
    repeat = {graph: r for graph, (_, r) in feeds.items()}
    print(json.dumps({"repeat": repeat, "peak_mb": _memory_mb("VmHWM")}))


def _graph_probe(
    model_dir: str, graph: str, group: str, names: str, runs: str, threads: str
) -> None:
    """A child of `measure`: prints {"row": `time_graph`'s on the calls of every sweep, "peak_mb"};
    `group`: JSON [[calls file, repeat], ...], a sweep each."""
    from .model_dir import read_model_dir

    placements = [Placement(*k.split(":")) for k in json.loads(names)]
    model = read_model_dir(model_dir, verify=False)
    calls, repeat = [], []
    for path, count in json.loads(group):
        calls += (these := _load_calls(path))
        repeat += [count] * len(these)
    row = time_graph(model, graph, calls, placements, int(runs), int(threads) or None, repeat)
    print(json.dumps({"row": row, "peak_mb": _memory_mb("VmHWM")}))


def _child(probe: str, args: list[str], what: str) -> Any:
    """Run this module's function `probe` in a fresh interpreter with `args`; the last line of
    its output, as JSON."""
    code = f"import sys; import pointocc_runtime.tune as t; t.{probe}(*sys.argv[1:])"
    child = subprocess.run(
        [sys.executable, "-c", code, *args], capture_output=True, text=True, check=False
    )
    if child.returncode != 0:
        raise RuntimeError(
            f"measuring {what} failed (exit {child.returncode}): {child.stderr.strip()[-2000:]}"
        )
    return json.loads(child.stdout.strip().splitlines()[-1])


def pipeline_memory_mb(
    model_dir: Path,
    sweeps: np.ndarray | list[np.ndarray],
    spec: dict[str, str],
    threads: int | None,
    point_chunk: int | None = None,
) -> float | None:
    """Peak resident memory (MB) of a fresh process that runs the frames of `sweeps`, in turn,
    `MEMORY_FRAMES` times over through the whole pipeline placed by `spec` ({graph:
    "provider:precision"}); None where the OS does not report it (not Linux)."""
    sweeps = as_sweeps(sweeps)
    with tempfile.TemporaryDirectory(prefix="pointocc-tune-") as tmp:
        clouds = [str(Path(tmp) / f"points.{i}.npy") for i in range(len(sweeps))]
        for path, points in zip(clouds, sweeps):
            np.save(path, points)
        args = [str(model_dir), json.dumps(spec), json.dumps(clouds), str(threads or 0)]
        return _child("_pipeline_probe", [*args, json.dumps(point_chunk)], "the pipeline's memory")


def _memory_mb(field: str) -> float | None:
    """A /proc/self/status field in MB (VmHWM: the peak, which unlike getrusage's ru_maxrss
    starts afresh at exec, not at the parent's size when it forked), or None where there is
    none (not Linux)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024  # kB
    except OSError:
        pass
    return None


def _pipeline_probe(model_dir: str, spec: str, clouds: str, threads: str, point_chunk: str) -> None:
    """The child process of `pipeline_memory_mb` (`clouds`: JSON, the sweeps' .npy files):
    prints its peak in MB."""
    from .pipeline import Pipeline

    pipeline = Pipeline.from_dir(
        model_dir, int(threads) or None, json.loads(spec), verify=False,
        point_chunk=json.loads(point_chunk),
    )  # fmt: skip
    sweeps = [np.load(path) for path in json.loads(clouds)]
    run = pipeline.occupancy if pipeline.config.task == "occ" else pipeline.segment
    for _ in range(MEMORY_FRAMES):
        for cloud in sweeps:
            run(cloud)
    print(json.dumps(_memory_mb("VmHWM")))


def choose(
    measured: dict[str, dict[str, dict]],
    precision: str,
    min_gain: float = MIN_GAIN,
    refused: tuple[dict[str, str], ...] = (),
) -> tuple[dict[str, str], dict[str, dict[str, str]]]:
    """({graph: "provider:precision"}, {graph: {candidate: verdict}}) for runs at `precision`
    (see the module doc): of the combinations of each graph's candidates at fp32 or at
    `precision` that keep the exact and thread bounds and the gain, the one with the fastest
    frame that is not in `refused` (combinations whose memory broke the bound); the CPU
    provider everywhere when none is left."""
    why: dict[str, dict[str, str]] = {}
    options: dict[str, list[str]] = {}
    for graph, row in measured.items():
        why[graph], options[graph] = {"cpu:fp32": "reference"}, ["cpu:fp32"]
        for k, m in row.items():
            prec = k.partition(":")[2]
            if k == "cpu:fp32" or prec not in ("fp32", precision):
                continue
            if prec == "fp32" and m["max_rel"] > EXACT_MAX_REL:
                why[graph][k] = f"not exact: max_rel {m['max_rel']:.1e} > {EXACT_MAX_REL:g}"
            elif (m.get("threads_rel") or 0.0) > THREADS_MAX_REL:
                why[graph][k] = f"differs at 1 thread: max_rel {m['threads_rel']:.1e}"
            elif m["speedup"] < min_gain:
                why[graph][k] = f"{m['speedup']:.2f}x, under {min_gain:g}x"
            else:
                why[graph][k] = f"{m['speedup']:.2f}x"
                options[graph].append(k)
    graphs = list(measured)
    combos = [dict(zip(graphs, c)) for c in itertools.product(*(options[g] for g in graphs))]
    combos = [c for c in combos if c not in refused]

    def frame_ms(combo: dict[str, str]) -> float:
        return sum(measured[g][k]["median_ms"] for g, k in combo.items())

    return min(combos, key=frame_ms, default=dict.fromkeys(graphs, "cpu:fp32")), why


def settle(
    measured: dict[str, dict[str, dict]],
    precision: str,
    frame_mb: Any,
    ref_mb: float | None,
    max_extra_mb: float | None = MAX_EXTRA_MB,
) -> tuple[dict[str, str], float | None, list[dict], dict[str, dict[str, str]]]:
    """(placement, its frame's peak MB, [{placement, peak_mb} refused], verdicts): `choose`'s
    fastest combination whose frame, measured by `frame_mb(placement)` (None: not measured),
    peaks at most `max_extra_mb` above `ref_mb` (the CPU provider's); after `MAX_TRIES`
    combinations over the bound, the CPU provider everywhere."""
    refused: list[dict] = []
    for _ in range(MAX_TRIES):
        spec, why = choose(measured, precision, refused=tuple(r["placement"] for r in refused))
        mb = frame_mb(spec)
        if max_extra_mb is None or mb is None or ref_mb is None or mb - ref_mb <= max_extra_mb:
            return spec, mb, refused, why
        refused.append({"placement": spec, "peak_mb": mb})
    return dict.fromkeys(measured, "cpu:fp32"), ref_mb, refused, why


def tune(
    model_dir: str | Path,
    points: np.ndarray | list[np.ndarray],
    providers: tuple[str, ...] | None = None,
    runs: int = 5,
    threads: int | None = None,
    max_extra_mb: float | None = MAX_EXTRA_MB,
    memory: bool = True,
    out: str | Path | None = None,
    source: str | list[str] = "",
    log: Any = None,
    point_chunk: int | None = None,
) -> dict:
    """Measure, choose a placement for every precision the candidates run (`settle`), and write
    the file (default DIR/placement.json; written whole or not at all). Returns its document.

    `points`: one sweep or a list of them, measured together (`measure`); `source`: where each
    came from, as the file records it (one name, or one per sweep)."""
    from .model_dir import read_model_dir
    from .pipeline import check_point_chunk, check_threads, split_chunk
    from .preprocess import PointsError, check_points

    say = log or (lambda line: None)
    model, threads = read_model_dir(model_dir), check_threads(threads)
    point_chunk = check_point_chunk(point_chunk, model)
    sweeps = as_sweeps(points)
    sources = [source] * len(sweeps) if isinstance(source, str) else list(source)
    if not sweeps or len(sources) != len(sweeps):
        raise ValueError(f"tune takes one or more sweeps and a source for each, got "
                         f"{len(sweeps)} sweeps and {len(sources)} sources")  # fmt: skip
    for i, sweep in enumerate(sweeps):  # here, not in a child process's traceback
        try:
            sweeps[i] = check_points(sweep)
        except PointsError as err:
            if len(sweeps) == 1:
                raise
            raise PointsError(f"sweep {i + 1} of {len(sweeps)} ({sources[i]}): {err}") from None
    path = Path(out) if out is not None else model.path / PLACEMENT_FILE
    if not path.parent.is_dir():  # before minutes of measuring, not after
        raise FileNotFoundError(f"cannot write {path}: there is no folder {path.parent}")
    placements, skipped = candidates(providers)
    say(f"timing {', '.join(map(placement_name, placements))} on every graph ...")
    measured, measure_mb = measure(model.path, sweeps, placements, runs, threads, say, point_chunk)
    precisions = sorted({p.precision for p in placements}, key=lambda p: p != "fp32")
    peaks: dict[str, float | None] = {}  # {placement as JSON: its frame's peak}

    def frame_mb(spec: dict[str, str]) -> float | None:
        key = json.dumps(spec, sort_keys=True)
        if memory and key not in peaks:
            say(f"the frame's memory with {spec} ...")
            peaks[key] = pipeline_memory_mb(model.path, sweeps, spec, threads, point_chunk)
        return peaks.get(key)

    ref_mb = frame_mb(dict.fromkeys(measured, "cpu:fp32"))
    chosen, why, frames = {}, {}, {}
    for prec in precisions:
        spec, mb, refused, why[prec] = settle(measured, prec, frame_mb, ref_mb, max_extra_mb)
        chosen[prec] = spec
        frames[prec] = {"peak_mb": mb, "refused": refused}
    doc = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "manifest_sha256": sha256_file(model.path / MANIFEST),
        "machine": machine_record(placements),
        # a sweep each in "points", "count" and "point_chunk" (None: the projector unsplit)
        "measured_on": {
            "points": sources,
            "count": [len(sweep) for sweep in sweeps],
            "runs": runs,
            "threads": threads,
            "point_chunk": [split_chunk(point_chunk, model, len(sweep)) for sweep in sweeps],
        },
        "bounds": {
            "exact_max_rel": EXACT_MAX_REL,
            "threads_max_rel": THREADS_MAX_REL,
            "min_gain": MIN_GAIN,
            "max_extra_mb": max_extra_mb,
            "memory_frames": MEMORY_FRAMES,
        },
        "skipped": skipped,
        "graphs": measured,
        "measure_peak_mb": measure_mb,
        "cpu_peak_mb": ref_mb,
        "frames": frames,
        "placements": chosen,
        "why": why,
    }
    text = json.dumps(doc, indent=2) + "\n"
    write_atomic(path, lambda tmp: Path(tmp).write_text(text))
    return doc


def format_tune(doc: dict) -> str:
    """The measurement and the choices as a table."""
    graphs = doc["graphs"]
    keys = list(next(iter(graphs.values())))
    w = max(10, *(len(g) + 1 for g in graphs))  # the graph column: point_features is the longest
    counts = " + ".join(f"{n:,}" for n in doc["measured_on"]["count"])
    frames = "a frame" if len(doc["measured_on"]["count"]) == 1 else "frames"
    lines = [
        f"{doc['machine']['cpu']}, {frames} of {counts} points, median of "
        f"{doc['measured_on']['runs']} runs (ms, speed-up over cpu, max_rel against cpu)",
        f"{'graph':<{w}}" + "".join(f"{k:>28}" for k in keys),
    ]
    for graph, row in graphs.items():
        cells = [
            f"{row[k]['median_ms']:9.1f} {row[k]['speedup']:5.2f}x {row[k]['max_rel']:7.1e}"
            for k in keys
        ]
        lines.append(f"{graph:<{w}}" + "".join(f"{c:>28}" for c in cells))
    for name, why in doc["skipped"].items():
        lines.append(f"not measured: {name}: {why}")

    def mb(value: float | None) -> str:
        return "-" if value is None else f"{value:.0f} MB"

    measuring = ", ".join(f"{k} {mb(v)}" for k, v in doc["measure_peak_mb"].items())
    lines.append(f"peak memory of the processes that measured them: {measuring}")
    lines.append(f"the frame's peak memory with cpu everywhere: {mb(doc['cpu_peak_mb'])}")
    for prec, chosen in doc["placements"].items():
        frame = doc["frames"][prec]
        lines.append(f"--provider tuned --precision {prec} (frame's peak {mb(frame['peak_mb'])}):")
        for graph, placement in chosen.items():
            others = "; ".join(
                f"{k} {v}" for k, v in doc["why"][prec][graph].items() if k != placement
            )
            lines.append(f"  {graph:<{w}} {placement:<16} ({others})")
        for r in frame["refused"]:
            lines.append(f"  over the memory bound: {r['placement']}, {mb(r['peak_mb'])}")
    return "\n".join(lines)
