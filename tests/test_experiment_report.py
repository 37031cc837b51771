"""The experiment report's tables rendered from records (no cell runs): the η sweep, the layout
ablation and the pooled-success section."""

from __future__ import annotations

import pytest

from hpga_fast.experiment import load_grid
from hpga_fast.experiment.report import render


@pytest.fixture(scope="module")
def shipped():
    return {name: load_grid(name) for name in ("eta-sweep", "layout-ablation")}


def _records_for(grid, success_of) -> dict:
    return {
        c.id: {
            "cell": c.id,
            "success": success_of(c),
            "met_s": 1.0,
            "card": "NVIDIA H100",
            "git_commit": "abc",
            "torch": "2.x",
            "n_rollouts": 50,
        }
        for c in grid.cells
        if success_of(c) is not None
    }


def test_report_eta_sweep_and_ablation(tmp_path, shipped):
    eta = shipped["eta-sweep"]

    def eta_success(c):
        e = c.variant.as_dict()["diffusion.eta"]
        if c.network == "hpga_t" and e == 1.0:
            return None  # not run yet
        return round(0.5 + 0.1 * c.seed - (0.3 if c.network == "hpga_u" and e == 0 else 0), 2)

    md = render(eta, _records_for(eta, eta_success), plots=tmp_path)
    row = next(ln for ln in md.splitlines() if ln.startswith("| hPGA-U (State), stack"))
    cols = [x.strip() for x in row.split("|")[2:-1]]
    assert cols[0] == "0.40 ± 0.16 (5/5)" and cols[1] == "0.70 ± 0.16 (5/5)"
    row_t = next(ln for ln in md.splitlines() if ln.startswith("| hPGA-T (State), stack"))
    assert row_t.rstrip().endswith("| missing |")
    assert "Still unrun (5): `stack-hpga_t-state-s0-eta1`" in md
    assert "η ∈ [0.05, 0.75]" in md and (tmp_path / "eta-sweep-eta.png").is_file()
    # the paper table of a grid with variants labels them and gives no paper value there
    assert "| hPGA-U (State), eta0.05 | 0.70 ± 0.16 (5/5) |" in md

    abl = shipped["layout-ablation"]
    md = render(
        abl, _records_for(abl, lambda c: None if c.network == "trans_t" else 0.2 + c.seed / 10)
    )
    row = next(ln for ln in md.splitlines() if ln.startswith("| U-Net |"))
    assert row == (
        "| U-Net | 0.40 ± 0.16 (5/5) [0.24 ± 0.06] | 0.40 ± 0.16 (5/5) [0.26 ± 0.04] "
        "| 0.40 ± 0.16 (5/5) [0.96 ± 0.02] |"
    )
    assert "| Trans. | 0.40 ± 0.16 (5/5) [0.58 ± 0.04] | missing [0.62 ± 0.04] |" in md


def test_report_pools_rollouts_and_shows_the_validation_loss():
    grid = load_grid("fidelity-final-stack")
    success = {("unet", 0): 0.5, ("unet", 1): 0.3, ("hpga_u", 0): 0.2}  # hpga_u s1, s2 unrun
    recs = _records_for(grid, lambda c: success.get((c.network, c.seed)))
    for r in recs.values():
        c = next(c for c in grid.cells if c.id == r["cell"])
        r.update(seed=c.seed, val_loss_eps=0.03 + c.seed / 1000)
    recs["stack-unet-s1"]["n_rollouts"] = 150  # pooled by rollouts, not by seeds
    md = render(grid, recs)
    rows = {ln.split("|")[1].strip(): ln for ln in md.splitlines() if "| stack | " in ln}
    unet = [x.strip() for x in rows["U-Net (State), stack-unet"].split("|")[2:-1]]
    # (0.5 · 50 + 0.3 · 150) / 200 = 0.35, SE √(0.35 · 0.65 / 200) = 0.0337
    assert unet == ["stack", "0, 1 (2/3)", "0.50 / 0.30", "0.350 ± 0.034 (200)",
                    "0.0300 / 0.0310 (0.0305)"]
    hpga = [x.strip() for x in rows["hPGA-U (State), stack-hpga_u"].split("|")[2:-1]]
    assert hpga[1:4] == ["0 (1/3)", "0.20", "0.200 ± 0.057 (50)"]
    # the open-loop fit on the held-out demos, where a record has one
    recs["stack-unet-s0"]["open_loop_val"] = {"action_pos": 0.04, "rot_deg": 5.0}
    recs["stack-unet-s1"]["open_loop_val"] = {"action_pos": 0.02, "rot_deg": 3.0}
    rows = {ln.split("|")[1].strip(): ln for ln in render(grid, recs).splitlines()
            if "| stack | " in ln}  # fmt: skip
    assert rows["U-Net (State), stack-unet"].endswith("| 0.0300 m, 4.0° (2) |")
    assert rows["hPGA-U (State), stack-hpga_u"].endswith("| missing |")
    # without a validation loss in any record the section is left out
    for r in recs.values():
        del r["val_loss_eps"]
    assert "Pooled success" not in render(grid, recs)
