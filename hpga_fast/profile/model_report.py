"""The ``model`` result document as markdown, and its ratios against the paper's MET."""

from __future__ import annotations

import math

from hpga_fast.profile.paper import PAPER_LABEL, RATIOS, VS_EAGER_UNET_TARGET

__all__ = ["TRACE_STEPS", "entry_key", "model_markdown", "ratio_rows", "result_precision"]

# eager steps a ``trace`` entry profiles
TRACE_STEPS = 5


def entry_key(network: str, backend: str, mode: str) -> str:
    """Result key: ``"<network>@<backend>"`` (eager) or ``"<network>@<backend>+<mode>"``."""
    return f"{network}@{backend}" + ("" if mode == "eager" else f"+{mode}")


def ratio_rows(networks: dict[str, dict], eager_unet: dict | None) -> list[dict]:
    rows = []
    for key, e in networks.items():
        if "error" in e or e.get("mode") == "trace":
            continue
        for (num, den), (paper, target) in RATIOS.items():
            if e["network"] != num:
                continue
            base = networks.get(entry_key(den, "none", e["mode"]))
            if base is None or "error" in base:
                continue
            rows.append(
                {
                    "ratio": f"{num}/{den}",
                    "numerator": key,
                    "denominator": entry_key(den, "none", e["mode"]),
                    "met_ratio": e["met_s"] / base["met_s"],
                    "step_ratio": e["ms_per_step"] / base["ms_per_step"],
                    "paper": paper,
                    "paper_label": PAPER_LABEL[(num, den)],
                    "target": target,
                    "met": e["met_s"] / base["met_s"] <= target,
                }
            )
        if e["network"] == "hpga_u" and e["mode"] != "eager" and eager_unet is not None:
            r = e["ms_per_step"] / eager_unet["ms_per_step"]
            rows.append(
                {
                    "ratio": "hpga_u/eager unet (step)",
                    "numerator": key,
                    "denominator": entry_key("unet", "none", "eager"),
                    "met_ratio": e["met_s"] / eager_unet["met_s"],
                    "step_ratio": r,
                    "paper": None,
                    "paper_label": "–",
                    "target": VS_EAGER_UNET_TARGET,
                    "met": r <= VS_EAGER_UNET_TARGET,
                }
            )
    return rows


def _f(x: float | None, fmt: str = "{:.2f}") -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else fmt.format(x)


_PRECISION_TEXT = {
    "tf32": "TF32 for every network (torch matmuls, cuDNN convolutions, Triton GEMMs)",
    "ieee": "exact fp32 for every network (TF32 off in torch, cuDNN and the Triton GEMMs)",
    "torch": "torch defaults (cuDNN convolutions in TF32; matmuls and Triton GEMMs exact fp32)",
}


def result_precision(result: dict) -> str:
    # results written before --precision existed carry only the tf32 flag
    return result.get("precision") or ("tf32" if result.get("tf32") else "torch")


def _precision_text(result: dict) -> str:
    return _PRECISION_TEXT[result_precision(result)]


def model_markdown(result: dict) -> str:
    """The ``model`` result as markdown: one row per entry, then the ratios against the paper."""
    head = (
        f"Card: {result['device_name']} · torch {result['torch']} · triton {result['triton']} · "
        f"task {result['task']} ({result['samples']} samples) · "
        f"{_precision_text(result)}"
        f" · modes {', '.join(result['modes'])}\n"
        f"Command: `{result['command']}`"
        + "".join(f" · {k}={v}" for k, v in result.get("env", {}).items())
        + "\n\n"
        + (f"**Caveat:** {result['caveat']}\n\n" if result.get("caveat") else "")
        + "Split columns: mean ms per step, forward+backward of each part; other = normalisation, "
        "noising and loss glue; opt = clip + AdamW + schedule. Graph / compile rows time only "
        "the whole step.\n\n"
        "| entry | params | ms/step | MET s | samples/s | peak MB | encoder | denoiser | decoder "
        "| other | opt |\n|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    traces = []
    for key, e in result["networks"].items():
        if e.get("mode") == "trace":
            traces.append((key, e))
            continue
        if "error" in e:
            lines.append(f"| {key} | error: {e['error'][:120]} | | | | | | | | | |")
            continue
        s = e.get("split_ms", {})

        def part(name, s=s):
            if f"{name}_fwd" not in s and f"{name}_bwd" not in s:
                return "–"
            return _f(s.get(f"{name}_fwd", 0.0) + s.get(f"{name}_bwd", 0.0))

        note = (
            " †"
            if e.get("graph_overrides", {}).get("diffusion", {}).get("active_blades_only") is False
            else ""
        )
        met = _f(e["met_s"]) + ("*" if e.get("met_extrapolated") else "")
        lines.append(
            f"| {key}{note} | {e['parameters']['total'] / 1e6:.1f}M | {_f(e['ms_per_step'])} | "
            f"{met} | {_f(e['samples_per_s'], '{:.0f}')} | {_f(e['peak_mem_mb'], '{:.0f}')} | "
            f"{part('encoder')} | {part('denoiser')} | {part('decoder')} | {part('other')} | "
            f"{_f(s.get('optimizer'))} |"
        )
    foot = (
        "\n\\* MET extrapolated from the mean step (truncated epoch). † captured with "
        "`diffusion.active_blades_only=false` (the active-blade ε-MSE is not capturable).\n"
    )
    rat = ""
    if result.get("ratios"):
        rat = (
            "\n| ratio | numerator | MET ratio | step ratio | paper | target | met |\n"
            "|---|---|---|---|---|---|---|\n"
            + "\n".join(
                f"| {r['ratio']} | {r['numerator']} | {r['met_ratio']:.2f}× | "
                f"{r['step_ratio']:.2f}× | {r['paper_label']} | ≤ {r['target']:.2f}× | "
                f"{'yes' if r['met'] else 'no'} |"
                for r in result["ratios"]
            )
            + "\n"
        )
    return head + "\n".join(lines) + "\n" + foot + rat + _trace_markdown(traces)


def _trace_markdown(traces: list[tuple[str, dict]], top: int = 8) -> str:
    """The ``trace`` entries: launches and busy time per step, then the heaviest kernels."""
    if not traces:
        return ""
    out = [
        "\n### Where the step's time goes (`--modes trace`, torch.profiler, "
        f"{traces[0][1].get('trace_steps', TRACE_STEPS)} eager steps)\n",
        "| entry | launches / step | busy ms / step | wall ms / step "
        "| heaviest (ms / step, calls) |",
        "|---|---|---|---|---|",
    ]
    for key, e in traces:
        if "error" in e:
            out.append(f"| {key} | error: {e['error'][:120]} | | | |")
            continue
        heavy = "; ".join(
            f"`{r['name'][:48]}` {r['ms']:.2f} ({r['calls']:.0f})" for r in e["top"][:top]
        )
        out.append(
            f"| {key} | {e['launches_per_step']:.0f} {e['timeline']} | "
            f"{e['busy_ms_per_step']:.2f} | {e['wall_ms_per_step']:.2f} | {heavy} |"
        )
    return "\n".join(out) + "\n"
