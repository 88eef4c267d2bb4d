"""Where each graph runs: an onnxruntime execution provider and a precision, chosen per graph.

    placement = resolve_placement("openvino", precision="bf16", graphs=("projector", ...))
    options, providers = session_setup(placement["backbone"], threads=2)

Providers (`--provider`):
    cpu       onnxruntime's own CPU kernels (the default; fp32 exact)
    openvino  Intel's OpenVINO provider: fp32 (INFERENCE_PRECISION_HINT f32, exact to float32
              rounding) or bf16 (AMX / AVX-512 BF16 matrix units, approximate). Reached
              through the `onnxruntime-ep-openvino` plugin (`pointocc[openvino]`), which
              offers Intel CPUs only, or through OpenVINO's own build of onnxruntime
              (`onnxruntime-openvino`, in place of `onnxruntime`), which runs on any x86-64
              CPU (`openvino_backend`)
    cuda      onnxruntime-gpu's CUDA provider: fp32
    tensorrt  onnxruntime-gpu's TensorRT provider: fp32 or fp16

A placement spec is a provider name, applied where that provider measured faster than the CPU
provider (`PREFERRED`; every other graph stays on cpu), or `graph=provider` pairs separated by
commas, with `*` for every graph (`*=openvino`, `backbone=openvino,head=cpu`). A pair may name
its graph's precision, `graph=provider:precision`, which wins over the run's precision for that
graph (`*=openvino:bf16,head=openvino:fp32`: the point head exact, every other graph at bf16).

A provider never falls back silently: one that is not installed or finds no device fails with a
line that says what to install, sessions are created with onnxruntime's CPU fallback disabled
(a graph with a node the provider cannot run fails to load instead of running partly on the CPU),
and each session is checked to hold the provider it asked for.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import onnxruntime as ort

PROVIDERS = ("cpu", "openvino", "cuda", "tensorrt")
#: Precisions each provider can run an fp32 graph at (the first is its default).
PRECISIONS = {
    "cpu": ("fp32",),
    "openvino": ("fp32", "bf16"),
    "cuda": ("fp32",),
    "tensorrt": ("fp32", "fp16"),
}
#: onnxruntime's name of each provider.
ORT_NAMES = {
    "cpu": "CPUExecutionProvider",
    "openvino": "OpenVINOExecutionProvider",
    "cuda": "CUDAExecutionProvider",
    "tensorrt": "TensorrtExecutionProvider",
}
#: The graphs a provider name alone places on it, per precision: where it measured faster than the
#: CPU provider on the paper models' real sweeps (`python benchmarks/providers.py`; the figures:
#: docs/performance.md, "Per graph and execution provider"). Every other graph stays on cpu. The
#: fp32 projector stays on cpu although OpenVINO runs it faster: the gain costs most of a GB of
#: peak memory on `occ` (docs/performance.md, "Memory"). CUDA and TensorRT are unmeasured: every
#: graph they can hold.
ALL_GRAPHS = ("projector", "backbone", "head", "grid_head")
PREFERRED = {
    ("cpu", "fp32"): ALL_GRAPHS,
    ("openvino", "fp32"): ("backbone", "head", "grid_head"),
    ("openvino", "bf16"): ("projector", "backbone", "head", "grid_head"),
    ("cuda", "fp32"): ALL_GRAPHS,
    ("tensorrt", "fp32"): ALL_GRAPHS,
    ("tensorrt", "fp16"): ALL_GRAPHS,
}
#: The form of a graph each provider runs where the model directory holds it
#: (`contract.FORMS`): OpenVINO runs the heads' one-operator softplus as one fused kernel, faster
#: than the default form's five operators (whose Log it runs slowly), which onnxruntime's CPU
#: kernels in turn run faster than the one Softplus (docs/performance.md, "Facts about
#: onnxruntime that shaped the design"). Unmeasured providers run the default form.
FORM = {"openvino": "native"}
#: What to install for each provider.
INSTALL = {
    "openvino": "pip install 'pointocc[openvino]' (the onnxruntime-ep-openvino plugin, Intel "
    "CPUs), or onnxruntime-openvino in place of onnxruntime (OpenVINO's build, any x86-64 CPU)",
    "cuda": "install onnxruntime-gpu (a CUDA build of onnxruntime) in place of onnxruntime",
    "tensorrt": "install onnxruntime-gpu in place of onnxruntime, and TensorRT",
}
#: The plugin's registration name in onnxruntime.
OPENVINO_PLUGIN = "pointocc-openvino"
#: `_openvino()`'s answer when OpenVINO is compiled into this onnxruntime (onnxruntime-openvino).
BUILT_IN = "built-in"
_openvino_devices: list | str | None = None
#: CPU flags (Linux's /proc/cpuinfo names) of the units OpenVINO's bf16 runs on. Without one,
#: OpenVINO takes INFERENCE_PRECISION_HINT bf16 and runs fp32 without saying so.
BF16_FLAGS = ("avx512_bf16", "amx_bf16")


class ProviderError(RuntimeError):
    """A provider that cannot be used here, or a bad placement; the message says what to do."""


@dataclass(frozen=True)
class Placement:
    """Where one graph runs."""

    provider: str = "cpu"
    precision: str = "fp32"

    def __post_init__(self) -> None:
        if self.provider not in PROVIDERS:
            raise ProviderError(
                f"unknown provider {self.provider!r}; choose one of {', '.join(PROVIDERS)}"
            )
        allowed = PRECISIONS[self.provider]
        if self.precision not in allowed:
            hint = {
                "bf16": "bf16 runs on --provider openvino",
                "fp16": "fp16 runs on --provider tensorrt",
            }.get(self.precision, "")
            raise ProviderError(
                f"the {self.provider} provider runs fp32 graphs at {' or '.join(allowed)}, not "
                f"{self.precision!r}" + (f"; {hint}" if hint else "")
            )

    @property
    def exact(self) -> bool:
        return self.precision == "fp32"

    @property
    def key(self) -> str:
        """A short name for reports: "onnxruntime_fp32" (the CPU provider), "openvino_bf16"."""
        return f"{'onnxruntime' if self.provider == 'cpu' else self.provider}_{self.precision}"


def parse_placement(
    spec: str | dict[str, str] | None, graphs: tuple[str, ...], precision: str = "fp32"
) -> dict[str, str]:
    """A placement spec -> {graph: provider name} for the given graphs (see the module doc); a
    provider name alone places the graphs `PREFERRED` lists for it at `precision`."""
    return {g: name for g, (name, _) in _parse(spec, graphs, precision).items()}


def _parse(
    spec: str | dict[str, str] | None, graphs: tuple[str, ...], precision: str
) -> dict[str, tuple[str, str | None]]:
    """{graph: (provider name, the precision its pair names, or None)}."""
    if spec is None or spec == "":
        return dict.fromkeys(graphs, ("cpu", None))
    if isinstance(spec, dict):
        pairs = list(spec.items())
    elif "=" not in spec:
        name = spec.strip()
        if name not in PROVIDERS:
            raise ProviderError(
                f"unknown provider {name!r}; choose one of {', '.join(PROVIDERS)}, or give "
                "graph=provider pairs (e.g. backbone=openvino,head=cpu)"
            )
        preferred = PREFERRED.get((name, precision), PREFERRED[(name, PRECISIONS[name][0])])
        return {g: (name if g in preferred else "cpu", None) for g in graphs}
    else:
        pairs = []
        for item in spec.split(","):
            graph, sep, name = item.partition("=")
            if not sep:
                raise ProviderError(
                    f"placement {spec!r}: {item!r} is not graph=provider; write e.g. "
                    "backbone=openvino,head=cpu or a provider name alone"
                )
            pairs.append((graph.strip(), name.strip()))
    out: dict[str, tuple[str, str | None]] = dict.fromkeys(graphs, ("cpu", None))
    for graph, value in pairs:
        name, sep, named = value.partition(":")
        name, named = name.strip(), (named.strip() if sep else None)
        if name not in PROVIDERS:
            raise ProviderError(f"unknown provider {name!r}; choose one of {', '.join(PROVIDERS)}")
        if named is not None:
            Placement(name, named)  # raises with what the provider runs
        if graph == "*":
            out = dict.fromkeys(graphs, (name, named))
        elif graph in graphs:
            out[graph] = (name, named)
        else:
            raise ProviderError(
                f"placement names graph {graph!r}; this model has {', '.join(graphs)} (or *)"
            )
    return out


def resolve_placement(
    spec: str | dict[str, str] | None, precision: str | None, graphs: tuple[str, ...]
) -> dict[str, Placement]:
    """{graph: Placement}: providers from the spec; a precision a pair names applies to its
    graph, and `precision` (None: fp32) to every other graph whose provider runs it, the rest
    staying fp32. A reduced precision that no graph's provider runs is an error, never ignored."""
    precision = precision or "fp32"
    parsed = _parse(spec, graphs, precision)
    out = {}
    for graph, (name, named) in parsed.items():
        p = named or (precision if precision in PRECISIONS[name] else "fp32")
        out[graph] = Placement(name, p)
    if precision != "fp32" and not any(p.precision == precision for p in out.values()):
        unnamed = [name for name, named in parsed.values() if named is None]
        if unnamed:
            Placement(unnamed[0], precision)  # raises with the reason
        raise ProviderError(
            f"--precision {precision} applies to no graph: every pair of the placement names "
            "its own precision"
        )
    return out


def _openvino() -> list | str:
    """How this process reaches OpenVINO: the plugin's CPU devices (registering the plugin with
    onnxruntime once), or `BUILT_IN` where this onnxruntime is OpenVINO's own build. The plugin
    comes first where it offers a device; the build also serves where it offers none (an AMD
    CPU)."""
    global _openvino_devices
    if _openvino_devices is not None:
        return _openvino_devices
    built_in = ORT_NAMES["openvino"] in ort.get_available_providers()
    try:
        import onnxruntime_ep_openvino as plugin
    except ImportError:
        if built_in:
            _openvino_devices = BUILT_IN
            return BUILT_IN
        raise ProviderError(
            f"the openvino provider is not installed: {INSTALL['openvino']}"
        ) from None
    try:
        ort.register_execution_provider_library(OPENVINO_PLUGIN, plugin.get_library_path())
    except Exception as err:  # already registered by this process is fine
        if "already registered" not in str(err).lower():
            raise ProviderError(
                f"the openvino plugin failed to load into onnxruntime {ort.__version__} ({err}); "
                "it needs onnxruntime >= 1.23"
            ) from None
    devices = [
        d
        for d in ort.get_ep_devices()
        if d.ep_name == plugin.get_ep_name() and d.ep_metadata.get("ov_device") == "CPU"
    ]
    if not devices and built_in:
        devices = BUILT_IN
    if not devices:
        cpus = [d.device.vendor for d in ort.get_ep_devices() if d.ep_name == ORT_NAMES["cpu"]]
        vendor = cpus[0] if cpus else "unknown"
        raise ProviderError(
            f"the openvino plugin is installed but offers no device on this {vendor} CPU: "
            f"onnxruntime-ep-openvino {_plugin_version()} enumerates Intel devices only "
            "(microsoft/onnxruntime#31981); install onnxruntime-openvino in place of "
            "onnxruntime (OpenVINO's build, which runs on other x86-64 CPUs), or use "
            "--provider cpu here"
        )
    _openvino_devices = devices
    return devices


def openvino_backend() -> str:
    """Which way `--provider openvino` reaches OpenVINO here: "plugin" or "built-in" (raises
    ProviderError, saying what to install, where neither can)."""
    return BUILT_IN if _openvino() == BUILT_IN else "plugin"


def _plugin_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("onnxruntime-ep-openvino")
    except PackageNotFoundError:
        return "(unknown version)"


@functools.cache
def _cpuinfo(cpuinfo: str | Path, field: str) -> str | None:
    """The value of the first `field` line of a /proc/cpuinfo-style file, or None where the file
    cannot be read (not Linux) or has no such line. Read once per file, field and process."""
    try:
        lines = Path(cpuinfo).read_text().splitlines()
    except OSError:
        return None
    for line in lines:
        if line.startswith(field):
            return line.partition(":")[2].strip()
    return None


def cpu_bf16(cpuinfo: str | Path = "/proc/cpuinfo") -> bool | None:
    """Whether this CPU has bf16 units (`BF16_FLAGS`), or None where it cannot be told (no
    readable cpuinfo: not Linux)."""
    flags = _cpuinfo(cpuinfo, "flags")
    return None if flags is None else any(f in flags.split() for f in BF16_FLAGS)


def cpu_name(cpuinfo: str | Path = "/proc/cpuinfo") -> str:
    """The CPU's model name ("AMD EPYC 9R14"), or "CPU" where it cannot be read (not Linux):
    what OpenVINO's own build runs on, which onnxruntime does not report."""
    return _cpuinfo(cpuinfo, "model name") or "CPU"


def check_precision(placement: Placement) -> None:
    """Raise ProviderError where the placement's precision would not really be used here."""
    if placement.provider == "openvino" and placement.precision == "bf16" and cpu_bf16() is False:
        raise ProviderError(
            "bf16 on the openvino provider needs a CPU with AVX-512 BF16 or AMX, and this one "
            "has neither (OpenVINO would run fp32 without saying so); use --precision fp32 "
            "here, or an int8 export (pointocc export --precision int8)"
        )


def check_available(provider: str) -> None:
    """Raise ProviderError (saying what to install) unless the provider can run here."""
    if provider == "cpu":
        return
    if provider == "openvino":
        _openvino()
        return
    if ORT_NAMES[provider] not in ort.get_available_providers():
        raise ProviderError(
            f"the {provider} provider is not in this onnxruntime {ort.__version__} (it has "
            f"{', '.join(ort.get_available_providers())}): {INSTALL[provider]}"
        )


def session_setup(
    placement: Placement, options: ort.SessionOptions, threads: int | None = None
) -> list | None:
    """Configure `options` for a placement; returns the `providers` argument of
    ort.InferenceSession (None where the provider was added to the options)."""
    check_available(placement.provider)
    check_precision(placement)
    if placement.provider != "cpu":
        options.add_session_config_entry("session.disable_cpu_ep_fallback", "1")
    if placement.provider == "openvino":
        hint = {"fp32": "f32", "bf16": "bf16"}[placement.precision]
        cpu: dict[str, Any] = {"INFERENCE_PRECISION_HINT": hint}  # its own default is bf16
        if threads:
            cpu["INFERENCE_NUM_THREADS"] = threads
        config = {"load_config": json.dumps({"CPU": cpu})}
        if _openvino() == BUILT_IN:
            return [(ORT_NAMES["openvino"], {"device_type": "CPU", **config})]
        options.add_provider_for_devices(_openvino(), config)
        return None
    if placement.provider == "tensorrt":
        trt = {"trt_fp16_enable": "1" if placement.precision == "fp16" else "0"}
        return [(ORT_NAMES["tensorrt"], trt), ORT_NAMES["cuda"], ORT_NAMES["cpu"]]
    if placement.provider == "cuda":
        return [ORT_NAMES["cuda"], ORT_NAMES["cpu"]]
    return [ORT_NAMES["cpu"]]


def check_session(session: ort.InferenceSession, placement: Placement, graph: str) -> None:
    """The session's first provider must be the one asked for (onnxruntime drops an unusable
    provider with only a warning)."""
    got = session.get_providers()
    if not got or got[0] != ORT_NAMES[placement.provider]:
        raise ProviderError(
            f"{graph}: asked for the {placement.provider} provider but onnxruntime gave "
            f"{got}; {INSTALL.get(placement.provider, '')}"
        )


def graph_forms(
    placements: dict[str, Placement], held: dict[str, tuple[str, ...]]
) -> dict[str, str]:
    """{graph: the other form it runs in}: its provider's `FORM`, where the model directory
    holds that form of it (`held`, `ModelDir.forms`); every other graph runs its default form."""
    return {
        g: FORM[p.provider]
        for g, p in placements.items()
        if FORM.get(p.provider) in held.get(g, ())
    }


def versions(placements: dict[str, Placement]) -> dict[str, str]:
    """onnxruntime's version and that of every provider plugin in use."""
    out = {"onnxruntime": ort.__version__}
    if any(p.provider == "openvino" for p in placements.values()):
        if _openvino() == BUILT_IN:
            out["onnxruntime-openvino"] = ort.__version__
            out["openvino_device"] = cpu_name()
            return out
        dev = _openvino()[0]
        out["onnxruntime-ep-openvino"] = dev.ep_metadata.get("version", "?")
        out["openvino_device"] = dev.ep_metadata.get("FULL_DEVICE_NAME", "?")
    return out


__all__ = [
    "FORM",
    "INSTALL",
    "PRECISIONS",
    "PREFERRED",
    "PROVIDERS",
    "Placement",
    "ProviderError",
    "check_available",
    "check_precision",
    "check_session",
    "cpu_bf16",
    "cpu_name",
    "graph_forms",
    "openvino_backend",
    "parse_placement",
    "resolve_placement",
    "session_setup",
    "versions",
]
