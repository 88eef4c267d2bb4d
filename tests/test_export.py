"""The exported model directory: files, manifest, graph rules, atomic writes, a third opinion."""

import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import helper

from pointocc_export.checks import GraphCheckError, check_graph, lint_operators
from pointocc_export.exporter import ExportError, export_model
from pointocc_export.parity import MAX_REL, compare
from pointocc_export.tensorrt import tensorrt_problems
from pointocc_export.weights import build_model
from pointocc_runtime.config import PLANES, PointOccConfig, get_config
from pointocc_runtime.contract import (
    FORMS,
    SPLIT_GRAPHS,
    contracts,
    form_file,
    form_key,
    form_pairs,
    graph_names,
)
from pointocc_runtime.model_dir import read_model_dir, sha256_file
from pointocc_runtime.pipeline import Pipeline, projector_feed
from pointocc_runtime.preprocess import prepare_points
from pointocc_runtime.sampling import point_tables, row_bounds
from pointocc_runtime.split import chunk_bounds, pooled_slots, sweep_statistics
from pointocc_runtime.synthetic import toy_sweep


def graph_files(config) -> list[tuple[str, str, str]]:
    """(key, graph, file) of every graph file an export writes: each graph, then the heads'
    other forms under the same contract."""
    files = [(g, g, f"{g}.onnx") for g in graph_names(config) + SPLIT_GRAPHS]
    return files + [(form_key(g, f), g, form_file(g, f)) for g, f in form_pairs(config)]


#: onnx element types of the contracts' dtypes.
ONNX_DTYPES = {onnx.TensorProto.FLOAT: "float32", onnx.TensorProto.INT64: "int64"}

#: Static shapes at the graph boundaries, worked out by hand from the nano presets (C = 32,
#: 17 classes, 3 x 3 taps per plane; head hidden 64 for nano-seg, 128 for nano-occ): nano-seg's
#: partition is 64 x 44 x 16, so its neck rows are 32 * 22, 22 * 8 and 8 * 32; nano-occ's is
#: 128 x 192 x 16 (rows 64 * 96, 96 * 8, 8 * 64) and its head answers the full grid, of height
#: 16, so its grid table is (192 + 128, 16 * 128).
BOUNDARIES = {
    "nano-seg": {
        "projector.hw": [1, 32, 64, 44], "projector.wd": [1, 32, 44, 16],
        "projector.dh": [1, 32, 16, 64], "projector.hw_rows": ["M_hw", 8],
        "backbone.tpv_hw": [704, 64], "backbone.tpv_wd": [176, 64], "backbone.tpv_dh": [256, 64],
        "head.hw_index": ["Q", 9], "head.logits": ["Q", 17],
        "point_stats0.chunk_m2": [10], "point_stats3.var2": [128], "point_stats3.chunk_mean": [256],
        "point_features.point_features": ["n", 32], "planes.hw_grouped": ["M_hw", 256],
        "planes.dh": [1, 32, 16, 64],
    },
    "nano-occ": {
        "projector.hw": [1, 32, 128, 192], "projector.wd": [1, 32, 192, 16],
        "projector.dh": [1, 32, 16, 128], "projector.hw_rows": ["M_hw", 4],
        "backbone.tpv_hw": [6144, 128], "backbone.tpv_wd": [768, 128],
        "backbone.tpv_dh": [512, 128], "backbone.grid_table": [320, 2048], "head.logits": ["Q", 17],
        "grid_head.hw_table": ["R_hw", 128], "grid_head.side_table": ["R", 2048],
        "grid_head.side_matrix": ["G", "R"],
        "grid_head.logits": ["G", 16, 17],
        "point_features.point_features": ["n", 32], "planes.wd_grouped": ["M_wd", 128],
        "planes.hw": [1, 32, 128, 192],
    },
}  # fmt: skip


def file_signature(path) -> dict[str, list[dict]]:
    """The inputs and outputs an ONNX file declares, read from the file itself: name, dtype,
    and per axis its size or the name of its dynamic axis."""
    onx = onnx.load(str(path), load_external_data=False)

    def spec(value) -> dict:
        t = value.type.tensor_type
        dims = [d.dim_param if d.HasField("dim_param") else d.dim_value for d in t.shape.dim]
        return {"name": value.name, "dtype": ONNX_DTYPES[t.elem_type], "shape": dims}

    return {
        "inputs": [spec(v) for v in onx.graph.input],
        "outputs": [spec(v) for v in onx.graph.output],
    }


@pytest.mark.parametrize("name", ["nano-seg", "nano-occ"])
def test_contracts_are_the_files_signatures_and_the_hand_worked_shapes(exported, name):
    """The manifest's contract of each graph is what its ONNX file declares, and the shapes at
    the boundaries are the ones worked out by hand (`BOUNDARIES`), not the contract's own maths."""
    path, model = exported(name)
    manifest = json.loads((path / "manifest.json").read_text())
    declared = {}
    for g in graph_names(model.config) + SPLIT_GRAPHS:
        entry = manifest["graphs"][g]
        signature = file_signature(path / entry["file"])
        assert {k: entry[k] for k in ("inputs", "outputs")} == signature, g
        for spec in signature["inputs"] + signature["outputs"]:
            declared[f"{g}.{spec['name']}"] = spec["shape"]
    assert {k: declared[k] for k in BOUNDARIES[name]} == BOUNDARIES[name]


@pytest.mark.parametrize("name", ["nano-seg", "nano-occ"])
def test_model_directory_holds_its_graphs_and_a_complete_manifest(exported, name):
    path, model = exported(name)
    grid = ["grid_head.onnx", "grid_head.native.onnx"] if name == "nano-occ" else []
    split = ["point_features.onnx", "planes.onnx"] + [f"point_stats{i}.onnx" for i in range(4)]
    assert sorted(p.name for p in path.iterdir()) == sorted([
        "backbone.onnx", "head.onnx", "head.native.onnx", "manifest.json", "projector.onnx",
        *grid, *split,
    ])  # fmt: skip
    manifest = json.loads((path / "manifest.json").read_text())
    assert PointOccConfig.from_dict(manifest["config"]) == model.config
    assert manifest["opset"] == 18
    assert manifest["classes"]["names"][1] == "barrier"
    assert len(manifest["classes"]["colours"]) == 17
    assert manifest["parity"]["rewrite"]["max_rel"] <= MAX_REL
    assert manifest["parity"]["split_projector"]["max_rel"] <= MAX_REL
    for key, g, file in graph_files(model.config):
        entry = manifest["graphs"][g]
        if key != g:  # another form: listed under its graph, with its own hash and parity
            entry = entry["forms"][key.split(".")[1]]
        assert entry["file"] == file
        assert entry["sha256"] == sha256_file(path / entry["file"])
        assert manifest["parity"]["graphs"][key]["max_rel"] <= MAX_REL
        onx = onnx.load(str(path / entry["file"]), load_external_data=False)
        meta = {p.key: p.value for p in onx.metadata_props}
        assert PointOccConfig.from_json(meta["pointocc.config"]) == model.config
        assert meta["pointocc.graph"] == key
    heads = [g for g in graph_names(model.config) if g in FORMS]
    assert set(read_model_dir(path).forms) == set(heads) and heads


@pytest.mark.parametrize("name", ["nano-seg", "nano-occ"])
def test_the_heads_native_form_is_one_softplus_where_the_default_has_five_operators(exported, name):
    """The two softplus forms differ in exactly that: the native form's one Softplus (no
    threshold Where) stands where the default has relu(x) - log(sigmoid(|x|))."""
    path, model = exported(name)
    for g in [g for g in graph_names(model.config) if g in FORMS]:
        default = [n.op_type for n in onnx.load(str(path / f"{g}.onnx")).graph.node]
        native = [n.op_type for n in onnx.load(str(path / form_file(g, "native"))).graph.node]
        assert native.count("Softplus") == 1 and "Log" not in native and "Where" not in native
        assert default.count("Log") == 1 and "Softplus" not in default
        five = ["Relu", "Abs", "Sigmoid", "Log", "Sub"]
        assert sorted(native + five) == sorted(default + ["Softplus"]), g


@pytest.mark.parametrize("name", ["nano-seg", "nano-occ"])
def test_every_graph_passes_checker_lint_and_contract(exported, name):
    path, model = exported(name)
    cons = contracts(model.config)
    for _, g, file in graph_files(model.config):
        contract = cons[g]
        onx = onnx.load(str(path / file))
        check_graph(onx, contract)  # raises on any problem
        assert {o.domain for o in onx.opset_import} <= {"", "ai.onnx"}
        assert {n.domain for n in onx.graph.node} <= {"", "ai.onnx"}
    dynamic = {g: c.dynamic_axes for g, c in contracts(model.config).items()}
    # the pooling tree's 8 level lengths, then the last level's width (`pooling.pool_tree`)
    levels = lambda p: (*(f"T_{p}{i}" for i in range(1, 9)), f"A_{p}")  # noqa: E731
    assert dynamic["projector"] == (
        "N", *levels("hw"), "M_hw", *levels("wd"), "M_wd", *levels("dh"), "M_dh"
    )  # fmt: skip
    assert dynamic["backbone"] == () and dynamic["head"] == ("Q",)
    assert dynamic.get("grid_head", ("R_hw", "R", "G")) == ("R_hw", "R", "G")
    assert dynamic["point_stats0"] == dynamic["point_features"] == ("n",)
    assert dynamic["planes"] == ("M_hw", "M_wd", "M_dh")


@pytest.mark.parametrize("name", ["nano-seg", "nano-occ"])
def test_deployed_graphs_use_no_reducing_scatter_and_no_grid_sample(exported, name):
    """Pooling is a tree of gathers: no ScatterElements/ScatterND with a reduction (onnxruntime's
    ScatterElements(max) is single-threaded, its ScatterND(max) races with duplicate indices);
    the heads read the planes with Gather, not GridSample."""
    path, model = exported(name)
    for _, g, file in graph_files(model.config):
        onx = onnx.load(str(path / file), load_external_data=False)
        ops = {n.op_type for n in onx.graph.node}
        reductions = {
            n.op_type
            for n in onx.graph.node
            for a in n.attribute
            if a.name == "reduction" and helper.get_attribute_value(a).decode() != "none"
        }
        assert not reductions, (g, reductions)
        assert "GridSample" not in ops and "Resize" not in ops or g == "backbone", (g, ops)


def test_onnxruntime_fuses_the_backbone_gelu(exported, tmp_path):
    """The deployed Swin's GELU is written in the operator order onnxruntime fuses into one Gelu
    kernel; the fusion is what makes it fast, so losing it is a regression. (The optimised graph
    goes to the test's own folder: the shared export's folder must hold the export alone.)"""
    path, model = exported("nano-seg")
    options = ort.SessionOptions()
    options.optimized_model_filepath = str(tmp_path / "backbone.optimized.onnx")
    ort.InferenceSession(str(path / "backbone.onnx"), options, providers=["CPUExecutionProvider"])
    ops = [n.op_type for n in onnx.load(options.optimized_model_filepath).graph.node]
    blocks = sum(model.config.depths)  # one FFN each, run on each of the three planes
    assert "Erf" not in ops and ops.count("Gelu") == 3 * blocks


def test_onnxruntime_runs_the_ffn_in_its_blocked_convolution_layout(exported, tmp_path):
    """`ConvFFN` pays only if onnxruntime keeps conv -> Gelu -> conv in its NCHWc layout and folds
    the transposes around them into channels-last reorders: every Gelu sits between two blocked
    convolutions, and no Transpose is left next to one."""
    path, model = exported("nano-occ")
    options = ort.SessionOptions()
    options.optimized_model_filepath = str(tmp_path / "backbone.nchwc.onnx")
    ort.InferenceSession(str(path / "backbone.onnx"), options, providers=["CPUExecutionProvider"])
    nodes = onnx.load(options.optimized_model_filepath).graph.node
    producer = {o: n for n in nodes for o in n.output}
    consumers: dict[str, list] = {}
    for n in nodes:
        for i in n.input:
            consumers.setdefault(i, []).append(n)
    gelus = [n for n in nodes if n.op_type == "Gelu"]
    assert len(gelus) == 3 * sum(model.config.depths)
    for gelu in gelus:
        before, after = producer[gelu.input[0]], consumers[gelu.output[0]]
        assert (before.op_type, before.domain) == ("Conv", "com.microsoft.nchwc")
        assert [(n.op_type, n.domain) for n in after] == [("Conv", "com.microsoft.nchwc")]
        into = producer[before.input[0]]
        out = consumers[after[0].output[0]]
        assert into.op_type == "ReorderInput" and [n.op_type for n in out] == ["ReorderOutput"]
        for reorder in (into, out[0]):
            channels_last = {a.name: a.i for a in reorder.attribute}.get("channels_last")
            assert channels_last == 1, f"{reorder.name} kept its Transpose"


def _one_node_model(op, inputs, outputs, opset, domain="", **attrs):
    node = helper.make_node(
        op, [i.name for i in inputs], [o.name for o in outputs], domain=domain, **attrs
    )
    graph = helper.make_graph([node], "g", inputs, outputs)
    imports = [helper.make_opsetid("", opset)]
    if domain:
        imports.append(helper.make_opsetid(domain, 1))
    return helper.make_model(graph, opset_imports=imports)


def test_lint_rejects_attributes_the_opset_does_not_allow():
    f = onnx.TensorProto.FLOAT
    data = helper.make_tensor_value_info("data", f, [4])
    idx = helper.make_tensor_value_info("idx", onnx.TensorProto.INT64, [2])
    upd = helper.make_tensor_value_info("upd", f, [2])
    out = helper.make_tensor_value_info("out", f, [4])
    scatter16 = _one_node_model("ScatterElements", [data, idx, upd], [out], 16, reduction="max")
    assert any("reduction='max' is not allowed at opset 16" in p for p in lint_operators(scatter16))
    scatter18 = _one_node_model("ScatterElements", [data, idx, upd], [out], 18, reduction="max")
    assert lint_operators(scatter18) == []

    x = helper.make_tensor_value_info("x", f, [1, 1, 4, 4])
    grid = helper.make_tensor_value_info("grid", f, [1, 2, 2, 2])
    y = helper.make_tensor_value_info("y", f, [1, 1, 2, 2])
    gs18 = _one_node_model("GridSample", [x, grid], [y], 18, mode="linear")
    assert any("mode='linear' is not allowed at opset 18" in p for p in lint_operators(gs18))
    gs20 = _one_node_model("GridSample", [x, grid], [y], 20, mode="bilinear")
    assert any("mode='bilinear' is not allowed at opset 20" in p for p in lint_operators(gs20))

    custom = _one_node_model("Fancy", [x], [y], 18, domain="com.example")
    problems = lint_operators(custom)
    assert any("custom domain 'com.example'" in p for p in problems)
    assert any("com.example::Fancy" in p for p in problems)


def test_contract_check_rejects_an_undeclared_dynamic_axis(exported):
    path, model = exported("nano-seg")
    contract = contracts(model.config)["backbone"]
    onx = onnx.load(str(path / contract.file))
    onx.graph.input[0].type.tensor_type.shape.dim[2].dim_param = "H"
    with pytest.raises(GraphCheckError, match=r"input hw: shape \[1, 32, 'H', 44\]"):
        check_graph(onx, contract)


def test_export_refuses_to_replace_a_foreign_directory(tmp_path):
    target = tmp_path / "precious"
    target.mkdir()
    (target / "notes.txt").write_text("keep me")
    model, weights = build_model(get_config("nano-seg"), None, 0)
    with pytest.raises(ExportError, match="not a pointocc model directory"):
        export_model(model, target, weights=weights, log=lambda s: None)
    assert (target / "notes.txt").read_text() == "keep me"


def test_interrupted_export_leaves_nothing_behind(tmp_path, monkeypatch):
    import pointocc_export.exporter as exporter

    real = exporter.export_graph

    def failing(module, contract, *args, **kwargs):
        if contract.name == "backbone":
            raise KeyboardInterrupt
        return real(module, contract, *args, **kwargs)

    monkeypatch.setattr(exporter, "export_graph", failing)
    model, weights = build_model(get_config("nano-seg"), None, 0)
    with pytest.raises(KeyboardInterrupt):
        export_model(model, tmp_path / "model", weights=weights, log=lambda s: None)
    assert list(tmp_path.iterdir()) == []


def test_reexport_replaces_an_earlier_model_directory(int8_reexport, exported):
    """An export over an earlier model directory (fp32) replaces it whole (int8): the manifest
    and the graphs are the new export's, and nothing is left beside it."""
    src, _ = exported("nano-seg")
    target, rc, err = int8_reexport
    assert rc == 0, err
    before, after = read_model_dir(src).manifest, read_model_dir(target).manifest
    assert (before["precision"], after["precision"]) == ("fp32", "int8")
    assert after["graphs"]["backbone"]["sha256"] != before["graphs"]["backbone"]["sha256"]
    assert sorted(p.name for p in target.iterdir()) == sorted(p.name for p in src.iterdir())
    assert [p.name for p in target.parent.iterdir()] == ["model"]


def test_static_head_pads_the_last_chunk_and_changes_no_label(exported, static_export):
    dynamic_dir, _ = exported("nano-occ")
    static, dynamic = Pipeline.from_dir(static_export), Pipeline.from_dir(dynamic_dir)
    assert static.model.contracts["head"].inputs[-1].shape == (1000, 9)
    onx = onnx.load(str(static_export / "head.onnx"))
    assert [d.dim_value for d in onx.graph.input[3].type.tensor_type.shape.dim] == [1000, 9]
    prepared = static.prepare(toy_sweep(2500, seed=4))  # 2500 = 2 full chunks + a padded one
    a = static.query(static.tpv(prepared), prepared.queries)
    b = dynamic.query(dynamic.tpv(prepared), prepared.queries)
    assert a.shape == b.shape == (2500, 17)
    assert np.array_equal(a.argmax(1), b.argmax(1))
    assert compare(a, b)["max_rel"] < 1e-6


def test_static_grid_head_pads_the_last_chunk_and_changes_no_label(exported, static_export):
    dynamic_dir, model = exported("nano-occ")
    static = Pipeline.from_dir(static_export)
    hw_rows, rows = row_bounds(model.config, 3000)  # the most rows any call of 3000 reads
    inputs = {s.name: s.shape for s in static.model.contracts["grid_head"].inputs}
    hidden, height = model.config.head_hidden, model.config.occ_size[2]  # 128, 16
    assert inputs["hw_table"] == (hw_rows, hidden)
    assert inputs["side_table"] == (rows, height * hidden)
    assert inputs["side_matrix"] == (3000, rows)
    points = toy_sweep(4000, seed=5)
    a_labels, a_logits = static.occupancy(points, return_coarse=True)
    b_labels, b_logits = Pipeline.from_dir(dynamic_dir).occupancy(points, return_coarse=True)
    assert np.array_equal(a_labels, b_labels)
    assert compare(a_logits, b_logits)["max_rel"] < 1e-6


def _reference_outputs(onx: onnx.ModelProto, feed: dict) -> list[np.ndarray]:
    from onnx.reference import ReferenceEvaluator

    return ReferenceEvaluator(onx).run(None, feed)


@pytest.mark.parametrize("name", ["nano-seg", "nano-occ"])
def test_reference_evaluator_agrees_with_onnxruntime_on_every_graph(exported, name):
    """onnx.reference is a third, independent implementation of the operators."""
    path, model = exported(name)
    config = model.config
    prepared = prepare_points(toy_sweep(1500, seed=2), config)
    pipe = Pipeline.from_dir(path)
    feeds = {"projector": projector_feed(prepared)}
    planes = pipe.sessions["projector"].run(feeds["projector"])
    feeds["backbone"] = dict(zip(PLANES, planes))
    rows = dict(zip(pipe.sessions["backbone"].contract.output_names,
                    pipe.sessions["backbone"].run(feeds["backbone"])))  # fmt: skip
    feeds["head"] = {
        **{f"tpv_{p}": rows[f"tpv_{p}"] for p in PLANES},
        **point_tables(prepared.queries[:300], config),
    }
    if config.task == "occ":
        feeds["grid_head"] = pipe.grid_chunks(50)[0].inputs(rows["tpv_hw"], rows["grid_table"])
    bounds = chunk_bounds(prepared.num_points, 700)
    stats = sweep_statistics(pipe.run_graph, prepared.features, bounds)
    for i in range(4):
        inputs = pipe.model.contracts[f"point_stats{i}"].input_names
        feeds[f"point_stats{i}"] = {
            k: {"features": prepared.features[:700], **stats}[k] for k in inputs
        }
    feeds["point_features"] = {"features": prepared.features[:700], **stats}
    feeds["planes"] = pooled_slots(pipe.run_graph, prepared, config, bounds, stats)
    ours = {g: pipe.run_graph(g, feeds[g]) for g in graph_names(config) + SPLIT_GRAPHS}
    for key, g, file in graph_files(config):  # the heads' other forms against the same outputs
        onx = onnx.load(str(path / file))
        for a, b in zip(_reference_outputs(onx, feeds[g]), ours[g]):
            stats = compare(np.asarray(a), b)
            assert stats["max_rel"] < 1e-5, (key, stats)


@pytest.mark.parametrize("name", ["nano-seg", "nano-occ"])
def test_every_graph_meets_tensorrt_10s_documented_operator_support(exported, name):
    path, _ = exported(name)
    for key, _, file in graph_files(get_config(name)):
        assert tensorrt_problems(onnx.load(str(path / file))) == [], key


def test_the_tensorrt_check_reports_what_its_parser_rejects():
    from onnx import TensorProto

    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [4, 3])
    i = helper.make_tensor_value_info("i", TensorProto.INT64, [2, 1])
    u = helper.make_tensor_value_info("u", TensorProto.FLOAT, [2, 3])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [None])
    nodes = [
        helper.make_node("ScatterND", ["x", "i", "u"], ["s"], reduction="max", name="scatter"),
        helper.make_node("Unique", ["x"], ["q"], name="unique"),
        helper.make_node("Shape", ["x"], ["shape"], name="shape"),
        helper.make_node("ReduceSum", ["x", "shape"], ["y"], name="sum"),
    ]
    graph = helper.make_graph(nodes, "g", [x, i, u], [y])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    problems = tensorrt_problems(model)
    assert problems == [
        "scatter (ScatterND): reduction=b'max' is not supported",
        "unique (Unique): not in TensorRT 10's supported operators",
        "sum (ReduceSum): `axes` must be an initializer, got a computed tensor",
    ]
