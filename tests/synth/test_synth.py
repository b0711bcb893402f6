"""Synthetic cultures: each preset runs, the cultures differ as their facts say, output is
deterministic, the highD layout reads back, and bad input fails cleanly."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import dlirl.synth.build as build
from dlirl.cli import main
from dlirl.data.dataset import Dataset
from dlirl.errors import ConfigError
from dlirl.synth import list_presets, synthesize
from dlirl.synth.preset import load_preset, shift_preferences

MINUTES = 1.0
SEED = 7


@pytest.fixture(scope="module")
def cultures() -> dict[str, Dataset]:
    """Each built-in full preset (not the shifts of one: test_shift_presets.py) simulated once
    for one observed minute."""
    return {name: synthesize(name, MINUTES, SEED, progress=False) for name in list_presets()
            if load_preset(name).base is None}


def _lane_change_share(ds: Dataset) -> float:
    return float((ds.tracks.groupby("track_id")["lane_id"].nunique() > 1).mean())


def _median_time_headway(ds: Dataset) -> float:
    """Bumper-to-bumper gap to the vehicle ahead in the same lane, over own speed."""
    d = ds.tracks.sort_values(["frame", "lane_id", "x"])
    f, lane = d["frame"].to_numpy(), d["lane_id"].to_numpy()
    x, length, v = d["x"].to_numpy(), d["length"].to_numpy(), d["vx"].to_numpy()
    same = (f[1:] == f[:-1]) & (lane[1:] == lane[:-1]) & (v[:-1] > 1.0)
    gap = (x[1:] - length[1:] / 2) - (x[:-1] + length[:-1] / 2)
    return float(np.median(gap[same] / v[:-1][same]))


def test_every_preset_runs(cultures: dict[str, Dataset]) -> None:
    assert {"germany", "china", "usa"} <= set(cultures)
    for name, ds in cultures.items():
        ds.validate()
        df = ds.tracks
        rec = ds.meta.recordings[name]
        assert ds.meta.culture == name and ds.meta.source_format == "sumo-fcd"
        assert df["track_id"].nunique() > 20
        assert rec.frame_rate == 10.0
        assert df["t"].min() == 0.0 and df["t"].max() == pytest.approx(60.0 - 0.1)
        assert set(df["driver_type"]) == {"conservative", "moderate", "aggressive"}
        assert set(df["vehicle_class"]) <= {"car", "truck"}
        # only the observed road: lanes 1..n, x inside the observed edge (centres)
        assert df["lane_id"].between(1, rec.n_lanes).all()
        assert df["x"].min() > -15.0 and df["x"].max() <= rec.road_length
        # SUMO keeps vehicles inside the markings; y matches the lane the reader assigned
        b = np.asarray(rec.lane_boundaries)
        left, right = b[df["lane_id"] - 1], b[df["lane_id"]]
        inside = (df["y"] <= left + 0.6) & (df["y"] >= right - 0.6)
        assert inside.mean() > 0.99


def test_cultures_differ_as_their_facts_say(cultures: dict[str, Dataset]) -> None:
    speed = {k: float(ds.tracks["vx"].mean()) for k, ds in cultures.items()}
    assert speed["germany"] > speed["china"] + 3.0
    assert speed["germany"] > speed["usa"] + 3.0
    # highD: most speeds 15-45 m/s; AD4CHE / NGSIM: most speeds 0-25 m/s
    g = cultures["germany"].tracks["vx"]
    assert g.between(15.0, 45.0).mean() > 0.9
    for k in ("china", "usa"):
        assert cultures[k].tracks["vx"].between(0.0, 25.0).mean() > 0.8
    thw = {k: _median_time_headway(ds) for k, ds in cultures.items()}
    assert thw["germany"] > thw["china"] and thw["germany"] > thw["usa"]
    lc = {k: _lane_change_share(ds) for k, ds in cultures.items()}
    assert lc["china"] > lc["germany"] + 0.1  # frequent lane changes vs strong keep-right
    assert 0.1 < lc["usa"] < 0.5  # NGSIM: near 0.29


def test_lateral_motion_is_continuous(cultures: dict[str, Dataset]) -> None:
    for ds in cultures.values():
        df = ds.tracks
        changers = df.groupby("track_id")["lane_id"].transform("nunique") > 1
        d = df[changers]
        assert len(d) > 0
        tid, y, vy = d["track_id"].to_numpy(), d["y"].to_numpy(), d["vy"].to_numpy()
        same = tid[1:] == tid[:-1]
        dy = np.abs(np.diff(y))[same]
        # y moves by the lateral speed times the 0.1 s step, to SUMO's rounding of a
        # centimetre: no lane-width (3.5 m) jumps as posLat has at a lane change
        allowed = np.maximum(np.abs(vy[1:]), np.abs(vy[:-1]))[same] * 0.1 + 0.011
        assert (dy <= allowed).all()
        assert dy.max() < 0.5
        # lateral speeds stay near the presets' maxSpeedLat (<= 1.5 m/s); SUMO exceeds it
        # in rare evasive steps
        assert (np.abs(d["vy"]) <= 1.5 + 1e-9).mean() > 0.999
        assert (dy > 0.02).sum() > 50  # there is lateral motion to check


def _sha(p: Path) -> str:
    return hashlib.sha256((p / "tracks.parquet").read_bytes()).hexdigest()


def test_same_seed_same_bytes(tmp_path: Path) -> None:
    args = ["synth", "--culture", "germany", "--minutes", "0.5", "--no-progress"]
    assert main([*args, "--seed", "3", "-o", str(tmp_path / "a")]) == 0
    assert main([*args, "--seed", "3", "-o", str(tmp_path / "b")]) == 0
    assert main([*args, "--seed", "4", "-o", str(tmp_path / "c")]) == 0
    assert _sha(tmp_path / "a") == _sha(tmp_path / "b")
    assert (tmp_path / "a" / "meta.json").read_bytes() == (tmp_path / "b" / "meta.json").read_bytes()
    assert _sha(tmp_path / "a") != _sha(tmp_path / "c")


def test_highd_layout_reads_back(tmp_path: Path) -> None:
    from dlirl.data.formats.highd import read_highd

    out = tmp_path / "hd"
    assert main(["synth", "--culture", "germany", "--minutes", "0.3", "--seed", "2",
                 "--format", "highd", "-o", str(out), "--no-progress"]) == 0
    meta = pd.read_csv(out / "01_recordingMeta.csv")
    assert float(meta["frameRate"].iloc[0]) == 25.0
    back = read_highd(out).tracks
    ref = synthesize("germany", 0.3, 2, progress=False, step_length=build.HIGHD_STEP).tracks
    assert len(back) == len(ref)
    key = ["track_id", "frame"]
    back = back.sort_values(key).reset_index(drop=True)
    ref = ref.assign(frame=ref["frame"] + 1).sort_values(key).reset_index(drop=True)
    np.testing.assert_array_equal(back["track_id"], ref["track_id"])
    for col in ("t", "x", "y", "vx", "vy", "ax", "ay", "length", "width"):
        np.testing.assert_allclose(back[col], ref[col], atol=1e-6, err_msg=col)
    np.testing.assert_array_equal(back["lane_id"], ref["lane_id"])
    np.testing.assert_array_equal(back["vehicle_class"], ref["vehicle_class"])


# ------------------------------------------------------------------------------ bad input
def _fails(args: list[str], capsys: pytest.CaptureFixture[str], out: Path) -> str:
    rc = main(["synth", *args, "--minutes", "0.2", "--seed", "1", "-o", str(out),
               "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1, err
    assert not out.exists()
    assert not [p for p in out.parent.iterdir() if p.name.startswith(f".{out.name}")]
    return err[0]


def _preset_copy(tmp_path: Path, old: str, new: str) -> Path:
    from importlib import resources

    text = resources.files("dlirl.synth").joinpath("presets/germany.toml").read_text()
    assert old in text
    p = tmp_path / "mine.toml"
    p.write_text(text.replace(old, new, 1))
    return p


def test_unknown_culture(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    msg = _fails(["--culture", "atlantis"], capsys, tmp_path / "o")
    assert "unknown culture 'atlantis'" in msg and "germany" in msg
    msg = _fails(["--culture", str(tmp_path / "nothere.toml")], capsys, tmp_path / "o")
    assert "nothere.toml: no such preset file" in msg


def test_bad_minutes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["synth", "--culture", "germany", "--minutes", "-1", "-o", str(tmp_path / "o")])
    assert rc == 2 and "--minutes must be in (0, 1440], got -1.0" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    ("old", "new", "needle"),
    [
        ("tau = 1.5\n", "tau = -1.5\n", "drivers.moderate.tau: -1.5 is out of range (0, 10]"),
        ("lanes = 3 ", "lanes = 0 ", "road.lanes: 0 is out of range [1, 8]"),
        ("tau = 1.5\n", "\n", "drivers.moderate.tau: missing"),
        ("truck_share = 0.2", "truck_share = 'many'",
         "demand.truck_share: must be a number, got 'many'"),
        ("share = 0.5\n", "share = 0.6\n", "drivers.*.share: must sum to 1, got 1.1"),
        ("lcKeepRight = 4.0", "lcKepRight = 4.0",
         "drivers.moderate.lcKepRight: unknown key (did you mean 'lcKeepRight'?)"),
    ],
)
def test_bad_preset_values_name_the_key(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                        old: str, new: str, needle: str) -> None:
    path = _preset_copy(tmp_path, old, new)
    msg = _fails(["--culture", str(path)], capsys, tmp_path / "o")
    assert msg.strip().endswith(f"mine.toml: {needle}")


def test_user_copy_of_a_preset_is_used(tmp_path: Path) -> None:
    p = load_preset(_preset_copy(tmp_path, "lanes = 3 ", "lanes = 4 "))
    assert p.name == "germany" and p.road["lanes"] == 4
    assert [d.name for d in p.drivers] == ["conservative", "moderate", "aggressive"]


def test_missing_sumo_binary(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                             monkeypatch: pytest.MonkeyPatch) -> None:
    empty = tmp_path / "nobin"
    empty.mkdir()
    monkeypatch.setenv("DLIRL_SUMO_BIN", str(empty))
    msg = _fails(["--culture", "germany"], capsys, tmp_path / "o")
    assert "'netconvert' not found" in msg


def test_sumo_failing_mid_run_passes_its_message(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str],
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    real = build.run_tool

    def corrupt_net_after_netconvert(name: str, args: list[str], **kw: object) -> None:
        real(name, args, **kw)  # type: ignore[arg-type]
        if name == "netconvert":
            net = Path(str(kw["cwd"])) / "road.net.xml"
            net.write_text(net.read_text()[:2000])  # a truncated network file

    monkeypatch.setattr(build, "run_tool", corrupt_net_after_netconvert)
    msg = _fails(["--culture", "germany"], capsys, tmp_path / "o")
    assert msg.startswith("dlirl: error: sumo failed (exit code 1): Error:")
    assert "road.net.xml" in msg


# ------------------------------------------------------------------------ road building
def _net(tmp_path: Path, old: str, new: str) -> tuple[list[tuple[str, int, str, int]], dict[str, float]]:
    """netconvert the road of a changed germany preset: (from, lane, to, lane) connections
    between normal edges and each normal edge's speed."""
    import xml.etree.ElementTree as ET

    from dlirl.synth.sumo import run_tool

    preset = load_preset(_preset_copy(tmp_path, old, new))
    nod, edg, con = build.write_network_sources(preset, tmp_path)
    run_tool("netconvert", ["--node-files", nod.name, "--edge-files", edg.name,
                            "--connection-files", con.name, "-o", "n.net.xml",
                            "--offset.disable-normalization", "true"], cwd=tmp_path)
    root = ET.parse(tmp_path / "n.net.xml").getroot()
    conns = sorted((c.get("from", ""), int(c.get("fromLane", -1)), c.get("to", ""),
                    int(c.get("toLane", -1))) for c in root.iter("connection")
                   if not c.get("from", ":").startswith(":"))
    speeds = {e.get("id", ""): float(e.find("lane").get("speed", 0))  # type: ignore[union-attr]
              for e in root.iter("edge") if e.get("function") != "internal"}
    return conns, speeds


def test_lane_drop_keeps_the_left_lanes(tmp_path: Path) -> None:
    conns, _ = _net(tmp_path, 'bottleneck = "none"', 'bottleneck = "lane_drop"\nbottleneck_lanes = 1')
    # 3 lanes -> 1: only the leftmost main lane (SUMO index 2) continues, into narrow lane 0
    assert [c for c in conns if c[0] == "main"] == [("main", 2, "narrow", 0)]


def test_on_ramp_joins_an_acceleration_lane(tmp_path: Path) -> None:
    conns, _ = _net(tmp_path, 'bottleneck = "none"', 'bottleneck = "on_ramp"')
    assert [c for c in conns if c[0] in ("main", "ramp")] == [
        ("main", 0, "merge", 1), ("main", 1, "merge", 2), ("main", 2, "merge", 3),
        ("ramp", 0, "merge", 0)]
    # the acceleration lane (merge 0) ends: its vehicles must move left
    assert not [c for c in conns if c[0] == "merge" and c[1] == 0]


def test_slow_zone_speed(tmp_path: Path) -> None:
    _, speeds = _net(tmp_path, 'bottleneck = "none"', 'bottleneck = "slow_zone"\nbottleneck_speed = 6.0')
    assert speeds["slow"] == 6.0 and speeds["main"] == pytest.approx(36.1)


def test_on_ramp_culture_runs(tmp_path: Path) -> None:
    path = _preset_copy(tmp_path, 'bottleneck = "none"',
                        'bottleneck = "on_ramp"\nramp_vehicles_per_hour = 900.0')
    path.write_text(path.read_text().replace("warmup = 90.0", "warmup = 40.0"))
    ds = synthesize(path, 0.3, 1, progress=False)
    assert ds.tracks["track_id"].nunique() > 5
    assert ds.tracks["lane_id"].between(1, 3).all()


def test_shift_preferences_scales_only_the_drivers_preferences() -> None:
    base = load_preset("germany")
    calm = shift_preferences(base, {"tau": 1.5, "speedFactor": 0.8}, name="germany-calm")
    assert calm.name == "germany-calm"
    for d0, d1 in zip(base.drivers, calm.drivers, strict=True):
        assert d1.params["tau"] == pytest.approx(round(d0.params["tau"] * 1.5, 3))
        assert d1.params["speedFactor"] == pytest.approx(round(d0.params["speedFactor"] * 0.8, 3))
        assert d1.params["accel"] == d0.params["accel"] and d1.share == d0.share
    assert calm.drivers[0].params["tau"] == 2.7  # conservative: 1.8 s x 1.5
    assert (calm.road, calm.demand, calm.trucks) == (base.road, base.demand, base.trucks)
    with pytest.raises(ConfigError, match="maxSpeedLat is not a preference"):
        shift_preferences(base, {"maxSpeedLat": 2.0}, name="x")
    with pytest.raises(ConfigError, match="speedFactor"):  # 1.15 x 3 is out of range
        shift_preferences(base, {"speedFactor": 3.0}, name="x")


def test_the_null_shift_is_another_draw_and_a_speed_shift_drives_slower(
        cultures: dict[str, Dataset]) -> None:
    germany = cultures["germany"]
    null = synthesize("germany-null", MINUTES, SEED, progress=False)
    slower = synthesize("germany-speedfactor", MINUTES, SEED, progress=False)
    assert null.meta.extra["seed"] == SEED and null.meta.extra["sumo_seed"] == SEED + 1
    assert germany.meta.extra["sumo_seed"] == SEED
    # the same culture drawn anew: other vehicles, the same kind of traffic
    assert not germany.tracks[["x", "vx"]].head(1000).equals(null.tracks[["x", "vx"]].head(1000))
    assert null.tracks["vx"].mean() == pytest.approx(germany.tracks["vx"].mean(), rel=0.1)
    # desired speeds x 0.8 (trucks, already slower, keep theirs): cars clearly slower
    cars = {n: d.tracks[d.tracks["vehicle_class"] == "car"]["vx"].median()
            for n, d in (("germany", germany), ("slower", slower))}
    assert cars["slower"] < 0.9 * cars["germany"]
