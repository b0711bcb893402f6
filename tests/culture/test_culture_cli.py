"""``dlirl profile`` and ``dlirl compare``: outputs, plots, one-line errors with exit 2."""

from __future__ import annotations

import json

from dlirl.cli import main
from dlirl.culture.profile import CultureProfile
from dlirl.culture.schema import COMPARISON_SCHEMA, PROFILE_SCHEMA, check
from dlirl.testing.features import constant_accel_track, make_dataset


def _ds(tmp_path, name="ds", v0=25.0):
    tracks = {i: constant_accel_track(60, x0=30.0 * i, v0=v0, a=0.2, lane=1 + i % 3)
              for i in range(1, 7)}
    return str(make_dataset(tracks).write(tmp_path / name))


def test_profile_writes_json_and_plots(tmp_path, capsys) -> None:
    ds = _ds(tmp_path)
    out = tmp_path / "p.json"
    plots = tmp_path / "plots"
    assert main(["profile", ds, "-o", str(out), "--plots", str(plots), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["vehicles"] == 6 and res["output"] == str(out)
    doc = json.loads(out.read_text())
    check(doc, PROFILE_SCHEMA, what="profile")
    assert sorted(p.name for p in plots.iterdir()) == ["densities.png", "styles.png", "ttc.png"]
    assert all((plots / n).read_bytes()[:4] == b"\x89PNG" for n in ("densities.png", "ttc.png"))
    assert main(["profile", ds, "-o", str(tmp_path / "p5.json"), "--rate", "5"]) == 0
    assert "6 vehicles" in capsys.readouterr().out


def test_compare_datasets_and_profile_files(tmp_path, capsys) -> None:
    a, b = _ds(tmp_path, "a"), _ds(tmp_path, "b", v0=30.0)
    assert main(["profile", a, "-o", str(tmp_path / "a.json")]) == 0
    capsys.readouterr()
    out = tmp_path / "cmp.json"
    assert main(["compare", str(tmp_path / "a.json"), b, "-o", str(out), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    doc = json.loads(out.read_text())
    check(doc, COMPARISON_SCHEMA, what="comparison")
    assert doc["density_mse"]["vx"] > 0 and res["wasserstein"]["vx"] > 4.0
    assert main(["compare", a, str(tmp_path / "a.json"), "-o", str(out)]) == 0
    assert json.loads(out.read_text())["density_mse"]["vx"] == 0.0
    assert "density MSE" in capsys.readouterr().out


def test_bad_inputs_are_one_line_exit_2_and_write_nothing(tmp_path, capsys) -> None:
    out = tmp_path / "p.json"
    assert main(["profile", str(tmp_path / "missing"), "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing" in err[0]
    (tmp_path / "bad.json").write_text('{"label": "x"}')
    assert main(["compare", str(tmp_path / "bad.json"), str(tmp_path / "bad.json"),
                 "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.json" in err[0] and "not a valid culture profile" in err[0]
    assert not out.exists()
    ds = _ds(tmp_path)
    assert main(["profile", ds, "-o", str(out), "--rate", "7"]) == 2
    assert "not an integer multiple" in capsys.readouterr().err
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.json", "ds"]


def test_profile_file_loads_back(tmp_path) -> None:
    ds = _ds(tmp_path)
    assert main(["profile", ds, "-o", str(tmp_path / "p.json")]) == 0
    p = CultureProfile.load(tmp_path / "p.json")
    assert p.n_vehicles == 6 and p.lane_change_frequency == 0.0
