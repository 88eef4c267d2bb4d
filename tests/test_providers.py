"""Execution providers: placement specs, precisions, clear errors, no silent fallback, and the
OpenVINO provider for real where its plugin is installed."""

from __future__ import annotations

import json
import sys

import numpy as np
import onnxruntime as ort
import pytest

import pointocc_runtime.providers as providers
from pointocc.cli import main as cli
from pointocc_runtime.contract import SPLIT_GRAPHS
from pointocc_runtime.model_dir import ModelDirError
from pointocc_runtime.pipeline import Pipeline
from pointocc_runtime.providers import (
    Placement,
    ProviderError,
    check_session,
    graph_forms,
    parse_placement,
    resolve_placement,
)
from pointocc_runtime.synthetic import toy_sweep

SEG = ("projector", "backbone", "head")
OCC = ("projector", "backbone", "head", "grid_head")
try:
    providers.check_available("openvino")
    NO_OPENVINO = ""
except ProviderError as err:
    NO_OPENVINO = str(err)
needs_openvino = pytest.mark.skipif(bool(NO_OPENVINO), reason=NO_OPENVINO or "-")
#: OpenVINO's fp32 kernels sum in other orders than onnxruntime's: float32 rounding, about 3e-6
#: relative on the backbone's outputs (nano-seg, 20k points); bf16 keeps 8 mantissa bits.
OPENVINO_FP32_MAX_REL = 1e-4
OPENVINO_BF16_MIN_REL = 1e-3


@pytest.mark.parametrize(
    "spec, graphs, expected",
    [
        (None, SEG, dict.fromkeys(SEG, "cpu")),
        ("cpu", OCC, dict.fromkeys(OCC, "cpu")),
        # a provider alone: the graphs it measured faster on (fp32: all but the projector)
        ("openvino", OCC, {"projector": "cpu", "backbone": "openvino", "head": "openvino",
                           "grid_head": "openvino"}),
        ("*=openvino", SEG, dict.fromkeys(SEG, "openvino")),
        ("*=openvino,head=cpu", SEG, {"projector": "openvino", "backbone": "openvino",
                                      "head": "cpu"}),
        ("backbone=tensorrt", SEG, {"projector": "cpu", "backbone": "tensorrt", "head": "cpu"}),
        ({"head": "cuda"}, SEG, {"projector": "cpu", "backbone": "cpu", "head": "cuda"}),
    ],
)  # fmt: skip
def test_placement_specs(spec, graphs, expected):
    assert parse_placement(spec, graphs) == expected


def test_a_provider_alone_places_what_it_measured_faster_at_that_precision():
    """OpenVINO's bf16 projector is 2-4x faster; its fp32 one gains less and costs memory, so
    the provider alone leaves it on cpu at fp32 and places every graph at bf16."""
    assert parse_placement("openvino", SEG, "bf16") == dict.fromkeys(SEG, "openvino")
    assert parse_placement("openvino", SEG, "fp32")["projector"] == "cpu"
    assert resolve_placement("openvino", "bf16", OCC) == dict.fromkeys(
        OCC, Placement("openvino", "bf16")
    )
    placed = resolve_placement("openvino", "fp32", OCC)
    assert placed["projector"] == Placement("cpu", "fp32")
    assert placed["grid_head"] == placed["backbone"] == Placement("openvino", "fp32")


@pytest.mark.parametrize(
    "spec, match",
    [
        ("gpu", "unknown provider 'gpu'; choose one of cpu, openvino, cuda, tensorrt"),
        ("backbone=npu", "unknown provider 'npu'"),
        ("grid_head=openvino", "names graph 'grid_head'; this model has projector, backbone, head"),
        ("backbone=openvino,head", "'head' is not graph=provider"),
    ],
)
def test_bad_placement_specs_say_what_is_allowed(spec, match):
    with pytest.raises(ProviderError, match=match):
        parse_placement(spec, SEG)


def test_precision_applies_where_the_provider_runs_it_and_is_never_ignored():
    placed = resolve_placement("backbone=openvino,projector=openvino", "bf16", OCC)
    assert placed["backbone"] == placed["projector"] == Placement("openvino", "bf16")
    assert all(placed[g] == Placement("cpu", "fp32") for g in ("head", "grid_head"))
    assert not placed["backbone"].exact and placed["head"].exact
    # a reduced precision that no placed provider runs is an error, not a quiet fp32 run
    with pytest.raises(ProviderError, match="not 'bf16'; bf16 runs on --provider openvino"):
        resolve_placement("cpu", "bf16", SEG)
    with pytest.raises(ProviderError, match="not 'fp16'; fp16 runs on --provider tensorrt"):
        resolve_placement("*=openvino", "fp16", SEG)
    with pytest.raises(ProviderError, match="fp32 or fp16, not 'bf16'"):
        Placement("tensorrt", "bf16")


def test_a_pair_may_name_its_graph_s_precision():
    """`graph=provider:precision` keeps one graph exact (here the point head) while the rest
    runs at bf16."""
    bf16, fp32 = Placement("openvino", "bf16"), Placement("openvino", "fp32")
    placed = resolve_placement("*=openvino:bf16,head=openvino:fp32", None, SEG)
    assert placed == {"projector": bf16, "backbone": bf16, "head": fp32}
    # a named precision wins over the run's; the run's applies to the pairs that name none
    placed = resolve_placement("*=openvino,grid_head=openvino:fp32", "bf16", OCC)
    assert placed == {"projector": bf16, "backbone": bf16, "head": bf16, "grid_head": fp32}
    assert parse_placement("backbone=openvino:bf16", SEG)["backbone"] == "openvino"
    with pytest.raises(ProviderError, match="cpu provider runs fp32 graphs at fp32, not 'bf16'"):
        resolve_placement("backbone=cpu:bf16", None, SEG)
    with pytest.raises(ProviderError, match="--precision bf16 applies to no graph"):
        resolve_placement("*=openvino:fp32", "bf16", SEG)


@pytest.mark.skipif(
    "CUDAExecutionProvider" in ort.get_available_providers(), reason="CUDA is available here"
)
def test_a_missing_gpu_provider_fails_with_what_to_install(exported):
    path, _ = exported("nano-seg")
    for spec in ("cuda", "*=tensorrt"):
        with pytest.raises(
            ProviderError, match="not in this onnxruntime .*install onnxruntime-gpu"
        ):
            Pipeline.from_dir(path, provider=spec)


def _no_plugin(monkeypatch, built_in: bool):
    """This process as if the OpenVINO plugin were not installed, and onnxruntime were (or not)
    OpenVINO's own build, whose provider list holds OpenVINOExecutionProvider."""
    monkeypatch.setattr(providers, "_openvino_devices", None)
    monkeypatch.setitem(sys.modules, "onnxruntime_ep_openvino", None)  # import fails
    names = (
        ["OpenVINOExecutionProvider", "CPUExecutionProvider"]
        if built_in
        else ["CPUExecutionProvider"]
    )
    monkeypatch.setattr(providers.ort, "get_available_providers", lambda: names)


def test_a_missing_openvino_plugin_fails_with_what_to_install(exported, monkeypatch):
    path, _ = exported("nano-seg")
    _no_plugin(monkeypatch, built_in=False)
    with pytest.raises(ProviderError, match=r"not installed: pip install 'pointocc\[openvino\]'"):
        Pipeline.from_dir(path, provider="openvino")


def test_openvino_s_own_build_of_onnxruntime_serves_where_the_plugin_is_absent(monkeypatch):
    """onnxruntime-openvino (OpenVINO compiled into onnxruntime, any x86-64 CPU): the provider
    is given by name with its device and precision, CPU fallback still disabled, and reports
    name that build."""
    _no_plugin(monkeypatch, built_in=True)
    monkeypatch.setattr(providers, "cpu_bf16", lambda: True)
    assert providers.openvino_backend() == "built-in"
    options = ort.SessionOptions()
    got = providers.session_setup(Placement("openvino", "bf16"), options, threads=2)
    assert got == [("OpenVINOExecutionProvider", {
        "device_type": "CPU",
        "load_config": json.dumps({"CPU": {"INFERENCE_PRECISION_HINT": "bf16",
                                           "INFERENCE_NUM_THREADS": 2}}),
    })]  # fmt: skip
    assert options.get_session_config_entry("session.disable_cpu_ep_fallback") == "1"
    monkeypatch.setattr(providers, "cpu_name", lambda: "AMD EPYC 9R14")
    versions = providers.versions({"backbone": Placement("openvino", "fp32")})
    assert versions["onnxruntime-openvino"] == ort.__version__
    assert versions["openvino_device"] == "AMD EPYC 9R14"
    assert "onnxruntime-ep-openvino" not in versions


class _FakePlugin:
    """An onnxruntime_ep_openvino module whose library registers but offers no device."""

    @staticmethod
    def get_library_path():
        return "/nonexistent/libopenvino_plugin.so"

    @staticmethod
    def get_ep_name():
        return "OpenVINOExecutionProvider"


@pytest.mark.parametrize("built_in", [False, True])
def test_a_plugin_without_a_device_names_openvino_s_build_or_falls_to_it(monkeypatch, built_in):
    _no_plugin(monkeypatch, built_in)
    monkeypatch.setitem(sys.modules, "onnxruntime_ep_openvino", _FakePlugin)
    monkeypatch.setattr(providers.ort, "register_execution_provider_library", lambda *a: None)
    monkeypatch.setattr(providers.ort, "get_ep_devices", lambda: [])
    if built_in:
        assert providers.openvino_backend() == "built-in"
        return
    with pytest.raises(ProviderError, match="offers no device on this unknown CPU: .*install "
                       "onnxruntime-openvino in place of onnxruntime"):  # fmt: skip
        providers.check_available("openvino")


def test_bf16_is_refused_where_the_cpu_has_no_bf16_units(monkeypatch):
    """OpenVINO takes the bf16 hint on any CPU and runs fp32 where it has no bf16 units: that
    would be a silent change of precision, so it is an error."""
    _no_plugin(monkeypatch, built_in=True)
    monkeypatch.setattr(providers, "cpu_bf16", lambda: False)
    with pytest.raises(ProviderError, match="needs a CPU with AVX-512 BF16 or AMX"):
        providers.session_setup(Placement("openvino", "bf16"), ort.SessionOptions())
    providers.session_setup(Placement("openvino", "fp32"), ort.SessionOptions())  # fp32 is fine


@pytest.mark.parametrize(
    "text, expected",
    [
        ("processor\t: 0\nflags\t\t: fpu avx2 avx512f avx512_bf16 avx512_vnni\n", True),
        ("flags\t\t: fpu avx512f amx_bf16 amx_tile\n", True),
        ("flags\t\t: fpu sse4_2 avx2 fma\n", False),
        ("processor\t: 0\n", None),  # no flags line: cannot tell
    ],
)
def test_cpu_bf16_reads_the_cpu_flags(tmp_path, text, expected):
    info = tmp_path / "cpuinfo"
    info.write_text(text)
    assert providers.cpu_bf16(info) is expected
    assert providers.cpu_bf16(tmp_path / "missing") is None


def test_cpu_name_reads_the_model_name(tmp_path):
    info, bare = tmp_path / "cpuinfo", tmp_path / "bare"  # read once per file (cached)
    info.write_text("processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC 9R14\n")
    bare.write_text("processor\t: 0\n")
    assert providers.cpu_name(info) == "AMD EPYC 9R14"
    assert providers.cpu_name(bare) == "CPU"
    assert providers.cpu_name(tmp_path / "missing") == "CPU"


def test_a_session_that_did_not_get_its_provider_is_refused():
    """onnxruntime drops an unusable provider with a warning and runs on the CPU: the session's
    provider list is checked after creation."""

    class Fallen:
        def get_providers(self):
            return ["CPUExecutionProvider"]

    check_session(Fallen(), Placement("cpu"), "head")
    with pytest.raises(ProviderError, match="head: asked for the cuda provider but onnxruntime"):
        check_session(Fallen(), Placement("cuda"), "head")


def test_cli_errors_are_one_line_and_reports_say_where_graphs_ran(exported, tmp_path, capsys):
    path, _ = exported("nano-seg")
    out = tmp_path / "labels.bin"
    assert cli(["infer", "--model", str(path), "--out", str(out), "--precision", "bf16"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "pointocc infer: error: the cpu provider runs fp32 graphs at fp32, not 'bf16'; bf16 runs "
        "on --provider openvino"
    ]
    assert not out.exists()
    assert cli(["bench", "--model", str(path), "--runs", "1", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    # every graph of the directory, the split projector's too
    assert doc["runtime"]["graphs"] == {
        g: {"provider": "cpu", "precision": "fp32", "form": None} for g in SEG + SPLIT_GRAPHS
    }
    assert doc["runtime"]["exact"] is True
    assert doc["runtime"]["versions"]["onnxruntime"] == ort.__version__


def test_each_provider_runs_the_form_it_measured_faster_where_the_directory_holds_it():
    held = {"head": ("native",), "grid_head": ("native",)}
    placement = {
        "projector": Placement("openvino"),
        "backbone": Placement("openvino", "bf16"),
        "head": Placement("openvino"),
        "grid_head": Placement("cpu"),
    }
    assert providers.FORM == {"openvino": "native"}
    assert graph_forms(placement, held) == {"head": "native"}
    # a directory exported before the forms: every graph in its default form
    assert graph_forms(placement, {}) == {}
    assert graph_forms({g: Placement("cuda") for g in OCC}, held) == {}


def test_a_pipeline_switches_a_head_to_another_form_and_back(exported):
    """`use_form` reopens the graph from its other file; the native form's grid logits equal
    the default's to float32 rounding, and a form the directory lacks is refused."""
    path, _ = exported("nano-occ")
    pipe = Pipeline.from_dir(path, threads=2)
    assert pipe.forms == {}
    tpv = pipe.tpv(pipe.prepare(toy_sweep(3000, seed=5)))
    default = pipe.grid_logits(tpv).copy()
    pipe.use_form("grid_head", "native")
    assert pipe.describe()["graphs"]["grid_head"]["form"] == "native"
    native = pipe.grid_logits(tpv)
    assert 0 < np.abs(native - default).max() <= 1e-5 * np.abs(default).max()
    pipe.use_form("grid_head", None)
    assert np.array_equal(pipe.grid_logits(tpv), default)
    with pytest.raises(ModelDirError, match="holds no 'fast' form of grid_head"):
        pipe.use_form("grid_head", "fast")


# -- the OpenVINO provider, for real -----------------------------------------------------------


@needs_openvino
def test_openvino_runs_every_graph_and_fp32_matches_the_cpu_provider(exported):
    """Every graph of nano-seg on OpenVINO (CPU fallback disabled, so no node ran elsewhere):
    fp32 logits within OPENVINO_FP32_MAX_REL of the CPU provider's; bf16 measurably different
    (it really ran at reduced precision) yet the same labels on most points."""
    path, _ = exported("nano-seg")
    points = toy_sweep(6000, seed=3)
    cpu = Pipeline.from_dir(path, threads=2)
    ref_labels, ref = cpu.segment(points, return_logits=True)
    fp32 = Pipeline.from_dir(path, threads=2, provider="*=openvino")
    for name, session in fp32.sessions.items():
        assert session.session.get_providers()[0] == "OpenVINOExecutionProvider", name
    labels, logits = fp32.segment(points, return_logits=True)
    rel = np.abs(logits - ref).max() / np.abs(ref).max()
    assert rel <= OPENVINO_FP32_MAX_REL
    assert (labels == ref_labels).mean() > 0.999
    doc = fp32.describe()
    assert doc["exact"]
    assert doc["graphs"]["head"] == {"provider": "openvino", "precision": "fp32", "form": "native"}
    backend = providers.openvino_backend()
    assert doc["versions"][
        {"plugin": "onnxruntime-ep-openvino", "built-in": "onnxruntime-openvino"}[backend]
    ]

    bf16 = Pipeline.from_dir(path, threads=2, provider="*=openvino", precision="bf16")
    labels, logits = bf16.segment(points, return_logits=True)
    assert np.abs(logits - ref).max() / np.abs(ref).max() > OPENVINO_BF16_MIN_REL
    assert (labels == ref_labels).mean() > 0.9
    assert not bf16.describe()["exact"]


@needs_openvino
def test_parity_on_openvino_holds_the_exact_thresholds(exported, capsys):
    path, _ = exported("nano-seg")
    code = cli(["parity", "--model", str(path), "--provider", "openvino", "--repeats", "2",
                "--json"])  # fmt: skip
    doc = json.loads(capsys.readouterr().out)
    assert code == 0 and doc["passed"] and doc["precision"] == "fp32"
    assert doc["runtime"]["graphs"]["backbone"] == {
        "provider": "openvino", "precision": "fp32", "form": None,
    }  # fmt: skip
    assert doc["graphs"]["backbone"]["max_rel"] <= 1e-4


@needs_openvino
def test_parity_with_every_graph_at_bf16_is_judged_by_its_labels(exported, capsys):
    """`*=openvino` at bf16 puts the split projector's graphs at bf16 too: their planes then
    differ from the whole-sweep projector's by bf16 rounding (above the exact 1e-4), and the
    verdict rests on the reduced-precision label bar, as for every other bf16 graph. On nano-seg:
    with seeded weights bf16 keeps 99.4% of its labels there, but only 98% of nano-occ's wider
    decoder's voxels (whose seeded logits are closer together; trained ones keep 99.8%)."""
    path, _ = exported("nano-seg")
    code = cli(["parity", "--model", str(path), "--provider", "*=openvino", "--precision",
                "bf16", "--repeats", "2", "--json"])  # fmt: skip
    doc = json.loads(capsys.readouterr().out)
    graphs = doc["runtime"]["graphs"]
    assert all(graphs[g]["precision"] == "bf16" for g in SPLIT_GRAPHS)
    assert doc["split_projector"]["max_rel"] > 1e-4  # really at bf16, not silently exact
    assert doc["label_agreement"] >= 0.99
    assert code == 0 and doc["passed"] and doc["precision"] == "bf16"


@needs_openvino
def test_openvino_runs_the_heads_native_softplus_and_both_forms_hold_parity(exported, capsys):
    """On OpenVINO the heads run their one-Softplus form (`FORM`); parity proves both forms
    there, each within the exact thresholds."""
    path, _ = exported("nano-occ")
    pipe = Pipeline.from_dir(path, threads=2, provider="head=openvino,grid_head=openvino")
    assert pipe.forms == {"head": "native", "grid_head": "native"}
    code = cli(["parity", "--model", str(path), "--provider", "head=openvino,grid_head=openvino",
                "--repeats", "2", "--json"])  # fmt: skip
    doc = json.loads(capsys.readouterr().out)
    assert code == 0 and doc["passed"]
    for g in ("head", "head.native", "grid_head", "grid_head.native"):
        assert doc["graphs"][g]["max_rel"] <= 1e-4, g
    assert doc["runtime"]["graphs"]["grid_head"]["form"] == "native"
