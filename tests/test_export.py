"""CSV/NPZ export, RTS smoothing, and the record/export/plot commands."""
from __future__ import annotations

import numpy as np
import pytest

import hapticbridge as hb
from hapticbridge import record
from hapticbridge.cli import main
from hapticbridge.recording.export import EXPORT_COLUMNS, columns, read_csv, rts_smooth, to_csv, to_npz


@pytest.fixture(scope="module")
def rec(tmp_path_factory):
    path = tmp_path_factory.mktemp("export") / "s.mcap"
    with hb.open("mock://?realtime=0&hand=circle") as dev, dev.record(path):
        dev.servo_cf([0.0, 0.1, 0.2])
        dev.run(1.5)
    return record.load(path)


def test_csv_round_trips_every_column_exactly(rec, tmp_path):
    out = tmp_path / "s.csv"
    assert to_csv(rec, out) == len(rec)
    back = read_csv(out)
    want = columns(rec)
    assert list(back) == [c for c, _, _ in EXPORT_COLUMNS] == list(want)
    for name, col in want.items():
        np.testing.assert_array_equal(back[name], col, err_msg=name)
        assert back[name].dtype.kind == col.dtype.kind, name
    header = out.read_text().splitlines()[0].split(",")
    assert header[:4] == ["t_s", "tick", "seq", "raw1"] and "x_m" in header and "fz_N" in header


def test_npz_holds_the_same_columns(rec, tmp_path):
    to_npz(rec, tmp_path / "s.npz")
    with np.load(tmp_path / "s.npz") as z:
        for name, col in columns(rec).items():
            np.testing.assert_array_equal(z[name], col, err_msg=name)


def test_rts_smoothing_beats_the_noisy_angles():
    rng = np.random.default_rng(1)
    t = np.arange(1500) * 0.001
    truth = np.column_stack([0.3 * np.sin(2 * np.pi * 0.7 * t), 0.5 + 0.1 * np.cos(2 * np.pi * t), 0.2 * t])
    vel = np.column_stack([0.3 * 2 * np.pi * 0.7 * np.cos(2 * np.pi * 0.7 * t),
                           -0.1 * 2 * np.pi * np.sin(2 * np.pi * t), np.full_like(t, 0.2)])
    noisy = truth + rng.normal(0, 5e-4, truth.shape)
    qs, qds = rts_smooth(t, noisy, noise_rad=5e-4, accel_rad_s2=20.0)
    err_raw = np.sqrt(np.mean((noisy - truth) ** 2))
    err_s = np.sqrt(np.mean((qs - truth)[50:-50] ** 2))
    assert err_s < 0.4 * err_raw
    fd = np.gradient(noisy, t, axis=0)
    assert np.sqrt(np.mean((qds - vel)[50:-50] ** 2)) < 0.1 * np.sqrt(np.mean((fd - vel) ** 2))


def test_rts_smoothing_refuses_bad_input():
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        rts_smooth(np.arange(5.0), np.zeros((5, 2)))
    q = np.zeros((5, 3))
    q[2, 1] = np.nan
    with pytest.raises(ValueError, match="finite"):
        rts_smooth(np.arange(5.0), q)


@pytest.mark.slow
def test_cli_record_export_plot(tmp_path, capsys):
    mcap = tmp_path / "c.mcap"
    assert main(["record", "mock://?realtime=0", "-o", str(mcap), "--duration", "0.5", "--quiet",
                 "--plot", str(tmp_path / "c.png")]) == 0
    assert "wrote" in capsys.readouterr().out
    r = record.load(mcap)
    assert len(r) == 500 and r.gaps == 0
    assert (tmp_path / "c.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["export", str(mcap), "--csv", str(tmp_path / "c.csv"), "--smooth"]) == 0
    back = read_csv(tmp_path / "c.csv")
    assert len(back["t_s"]) == 500 and "q1s_rad" in back and "qd3s_rad_s" in back
    np.testing.assert_allclose(back["q1s_rad"], r.q[:, 0], atol=1e-3)
    assert main(["export", str(mcap), "--npz", str(tmp_path / "c.npz")]) == 0
    assert main(["plot", str(mcap), "-o", str(tmp_path / "p.png")]) == 0
    assert (tmp_path / "p.png").stat().st_size > 20_000
    capsys.readouterr()
    assert main(["plot", str(mcap), "-o", str(tmp_path / "noext")]) == 0   # matplotlib adds .png:
    assert capsys.readouterr().out.strip() == f"wrote {tmp_path / 'noext.png'}"   # say that name
    assert (tmp_path / "noext.png").exists() and not (tmp_path / "noext").exists()


@pytest.mark.slow
def test_cli_reports_bad_files(tmp_path, capsys):
    (tmp_path / "junk.mcap").write_bytes(b"nope")
    assert main(["export", str(tmp_path / "junk.mcap"), "--csv", str(tmp_path / "x.csv")]) == 1
    assert "not a readable MCAP" in capsys.readouterr().err
    assert main(["plot", str(tmp_path / "missing.mcap")]) == 1
    assert "cannot open" in capsys.readouterr().err
    assert main(["record", "mock://?realtime=0", "-o", "/dev/full", "--duration", "0.1", "--quiet"]) == 1
    assert "disk full" in capsys.readouterr().err


@pytest.mark.slow
def test_demo_records_by_default_and_names_its_files(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["demo", "--lockstep", "--seconds", "0.3", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "recorded hapticbridge-demo.mcap" in out and "plot hapticbridge-demo.png" in out
    r = record.load(tmp_path / "hapticbridge-demo.mcap")
    assert len(r) == 300 and r.gaps == 0
    assert (tmp_path / "hapticbridge-demo.png").stat().st_size > 20_000
    assert main(["demo", "--lockstep", "--seconds", "0.1", "--quiet", "--no-record", "--json"]) == 0
    assert '"recording": null' in capsys.readouterr().out
