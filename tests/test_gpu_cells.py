"""scripts/gpu_cells.py: the cells file is checked before anything runs, and what a call cut
short leaves is still packed into the one tar a GPU host returns (no training here)."""

import importlib.util
import json
import pathlib
import tarfile

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _mod():
    spec = importlib.util.spec_from_file_location("gpu_cells", ROOT / "scripts" / "gpu_cells.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize(
    "text,msg",
    [
        ("cells: 3\n", "needs a 'cells' list"),
        ("cells:\n  - {name: a, seed: 0}\n", "needs name, preset and seed"),
        (
            "cells:\n  - {name: a, preset: tiny, seed: 0}\n  - {name: a, preset: tiny, seed: 1}\n",
            "'a' appears twice",
        ),
        ("data: nowhere.hdf5\ncells:\n  - {name: a, preset: tiny, seed: 0}\n", "nowhere.hdf5"),
    ],
)
def test_bad_cells_file_is_one_line_and_exit_2(tmp_path, capsys, text, msg):
    f = tmp_path / "cells.yaml"
    f.write_text(text)
    with pytest.raises(SystemExit) as e:
        _mod().main([str(f), "--out", str(tmp_path / "out")])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert msg in err and len(err.splitlines()) == 1
    assert not (tmp_path / "out").exists()  # nothing written before the checks pass


def test_flags_are_checked(tmp_path, capsys):
    f = tmp_path / "cells.yaml"
    f.write_text(f"data: {f}\ncells:\n  - {{name: a, preset: tiny, seed: 0}}\n")
    with pytest.raises(SystemExit) as e:
        _mod().main([str(f), "--out", str(tmp_path / "out"), "--parallel", "0"])
    assert e.value.code == 2 and "--parallel must be >= 1, got 0" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        _mod().main([str(f), "--out", str(tmp_path / "out"), "--only", "zz*"])
    assert e.value.code == 2 and "no cell matches --only='zz*'" in capsys.readouterr().err


def test_cells_past_the_deadline_are_recorded_not_run_and_packed(tmp_path):
    f = tmp_path / "cells.yaml"
    f.write_text(
        f"data: {f}\ncells:\n  - {{name: a, preset: tiny, seed: 0}}\n"
        "  - {name: b, preset: tiny, seed: 1, flags: [--train.epochs=1]}\n"
    )
    out = tmp_path / "out"
    assert _mod().main([str(f), "--out", str(out), "--deadline-s", "0"]) == 0
    # OUT holds the summary and the one tar, nothing else (a GPU host returns few files)
    assert sorted(p.name for p in out.iterdir()) == ["cells.json", "cells.tar"]
    res = json.loads((out / "cells.json").read_text())
    assert [r["name"] for r in res] == ["a", "b"]
    assert all(r["status"].startswith("not started") for r in res)
    assert res[1]["flags"] == ["--train.epochs=1"]
    with tarfile.open(out / "cells.tar") as tf:
        names = set(tf.getnames())
    assert {"cells/a/cell.json", "cells/b/cell.json"} <= names
    assert not (ROOT / "runs" / "cells" / "a").exists()  # no run was started
