import csv
import json
from pathlib import Path

import pytest

from torchdrift.cli import main


def test_equilibria_command_writes_csv_and_figure(tmp_path):
    assert main(["equilibria", "--points", "6", "--out", str(tmp_path)]) == 0
    rows = list(csv.DictReader(open(tmp_path / "equilibria.csv")))
    assert len(rows) == 6 and all(r["converged"] == "True" for r in rows)
    assert float(rows[0]["V_mps"]) == __import__("pytest").approx(13.715, abs=1e-3)
    assert (tmp_path / "equilibria.png").stat().st_size > 10_000


def test_refit_command_trains_from_lap_logs(tmp_path):
    import torch

    from torchdrift.gp import load_checkpoint
    from torchdrift.logs import LapLog, load_laps
    from torchdrift.sim.synthetic import lqr_lap

    for lap in (1, 2):
        lqr_lap(torch.tensor([25.0, 35.0]), steps=60, lap=lap, seed=lap).save(
            tmp_path / "logs" / f"lap_{lap:02d}.npz")
    assert [lg.lap for lg in load_laps(tmp_path / "logs")] == [1, 2]
    assert isinstance(LapLog.load(tmp_path / "logs" / "lap_01.npz"), LapLog)
    out = tmp_path / "gp.pt"
    assert main(["refit", str(tmp_path / "logs"), "--out", str(out), "--iterations", "30"]) == 0
    trainer = load_checkpoint(out)
    assert trainer.updates == 2 and (trainer.dictionary.count == 50).all()


def test_refit_learns_the_residual_of_the_model_at_the_logs_period(tmp_path, capsys):
    # 20 Hz logs (torchdrift's design): the residual is the plant's step minus the nominal
    # model's 0.05 s step, not its 0.1 s one; a config of another period is named.
    import torch

    from torchdrift.dynamics import NominalModel, NominalParams
    from torchdrift.errors import DataError
    from torchdrift.gp.refit import refit_from_logs
    from torchdrift.sim.synthetic import lqr_lap

    log = lqr_lap(torch.tensor([25.0]), steps=40, dt=0.05)
    log.save(tmp_path / "logs" / "lap_01.npz")
    trainer, _ = refit_from_logs(tmp_path / "logs", tmp_path / "gp.pt", iterations=5)
    assert trainer.nominal.dt == 0.05
    torch.testing.assert_close(trainer.targets(log.x, log.u, log.x_next),
                               log.x_next - NominalModel(NominalParams(dt=0.05)).step(log.x, log.u))
    with pytest.raises(DataError, match=r"step 0\.05 s, the nominal model 0\.1 s"):
        refit_from_logs(tmp_path / "logs", tmp_path / "gp2.pt", nominal=NominalParams())
    with pytest.raises(DataError, match=r"learnt the residual of 0\.1 s steps"):
        refit_from_logs(tmp_path / "logs", tmp_path / "gp2.pt", iterations=5,
                        start=Path(__file__).parents[1] / "checkpoints"
                        / "gp_default_track_mu1_lap1.pt")
    paper = Path(__file__).parents[1] / "configs" / "paper.toml"
    _one_line_error(capsys, main(["refit", str(tmp_path / "logs"), "--out",
                                  str(tmp_path / "gp3.pt"), "--config", str(paper)]),
                    2, "run's own config")


def test_refit_reports_bad_logs_as_an_error(tmp_path, capsys):
    (tmp_path / "lap_01.npz").write_bytes(b"garbage")
    assert main(["refit", str(tmp_path), "--out", str(tmp_path / "gp.pt")]) == 2
    assert "cannot read lap log" in capsys.readouterr().err


def test_threads_default_to_one_and_bad_counts_are_named_errors(tmp_path, capsys):
    import torch

    before = torch.get_num_threads()
    try:
        assert main(["equilibria", "--points", "3", "--out", str(tmp_path)]) == 0
        assert torch.get_num_threads() == 1
        assert main(["--threads", "2", "equilibria", "--points", "3",
                     "--out", str(tmp_path)]) == 0
        assert torch.get_num_threads() == 2
        assert main(["--threads", "0", "equilibria", "--out", str(tmp_path)]) == 2
        assert "--threads" in capsys.readouterr().err
    finally:
        torch.set_num_threads(before)


def test_a_failed_refit_never_overwrites_a_checkpoint(tmp_path, capsys):
    import torch

    from torchdrift.gp import load_checkpoint
    from torchdrift.sim.synthetic import lqr_lap

    logs, one = tmp_path / "logs", tmp_path / "one"
    for lap in (1, 2):
        lqr_lap(torch.tensor([25.0, 35.0]), steps=40, lap=lap, seed=lap).save(
            logs / f"lap_{lap:02d}.npz")
    lqr_lap(torch.tensor([25.0]), steps=40, seed=3).save(one / "lap_01.npz")
    good = tmp_path / "good.pt"
    assert main(["refit", str(logs), "--out", str(good), "--iterations", "5"]) == 0
    before = good.read_bytes()
    bad = lqr_lap(torch.tensor([25.0, 35.0]), steps=40, lap=1, seed=1)
    bad.x_next[1, 5, 0] = float("nan")                 # a valid sample of scenario 1
    bad.save(logs / "lap_01.npz")
    probes = (
        (["refit", str(logs), "--out", str(good), "--iterations", "5"], "lap 1: scenarios [1]"),
        (["refit", str(one), "--out", str(good), "--start", str(good)], "holds 2 scenarios"),
        (["refit", str(logs), "--out", str(good), "--laps", "7"], r"no lap [7]"),
        (["refit", str(logs), "--out", str(tmp_path)], "is a folder"),
    )
    for argv, message in probes:
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err
        assert good.read_bytes() == before
    # --start honours --iterations (and keeps its dictionary capacity)
    cont = tmp_path / "cont.pt"
    assert main(["refit", str(logs), "--laps", "2", "--out", str(cont), "--start", str(good),
                 "--iterations", "3"]) == 0
    assert load_checkpoint(cont).settings.iterations == 3
    assert load_checkpoint(cont).updates == 3


def _small_toml(tmp_path, extra=""):
    from conftest import small_toml

    return small_toml(tmp_path / "small.toml", extra)


def _message(err: str) -> str:
    """The one line torchdrift printed (the progress bar, on stderr too, aside)."""
    lines = [ln for ln in err.split("\n") if ln.strip() and "closed loop" not in ln]
    assert len(lines) == 1 and lines[0].startswith("torchdrift:"), err
    return lines[0]


def _one_line_error(capsys, status, expected, *messages):
    err = capsys.readouterr().err
    assert status == expected, err
    line = _message(err)
    for m in messages:
        assert m in line, err


def test_bad_input_is_one_line_and_a_nonzero_exit(tmp_path, capsys):
    small = _small_toml(tmp_path)
    (tmp_path / "afile").write_text("x")
    probes = [
        (["laps", "--config", str(small), "--out", str(tmp_path / "afile")], "is a file"),
        (["laps", "--config", str(small), "--out", "/proc/1/no/such/folder"], "/proc/1/no"),
        (["equilibria", "--points", "0", "--out", str(tmp_path / "eq")], "--points"),
    ]
    for section, body, message in (
            ("protocol", "max_steps = 0", "protocol.max_steps"),
            ("protocol", 'dt = "0.1"', "'protocol.dt' must be a number"),
            ("admm", "max_iterations = 0", "max_iterations"),
            ("admm", "rho_update_every = 0", "rho_update_every"),
            ("nominal", "dt = 0.1", "must equal nominal.dt")):
        bad = tmp_path / f"{section}_{len(probes)}.toml"
        bad.write_text(f"[{section}]\n{body}\n")
        probes.append((["laps", "--config", str(bad), "--out", str(tmp_path / "o")], message))
    # a checkpoint of another step length, named before --out is touched
    fast_gp = Path(__file__).parents[1] / "checkpoints" / "gp_default_track_mu1_lap1_20hz.pt"
    probes.append((["laps", "--config", str(small), "--gp", str(fast_gp), "--out",
                    str(tmp_path / "gp_out")], "learnt the residual of a 0.05 s step"))
    for argv, message in probes:
        _one_line_error(capsys, main(argv), 2, message)
    assert not (tmp_path / "gp_out").exists()


def test_an_impossible_track_in_a_grid_is_named_before_the_folder_is_touched(tmp_path,
                                                                               capsys):
    # Transitions too long for the radii turn by more than pi: the scenario and the reason,
    # and no config.json left to make the next run refuse the folder.
    small = _small_toml(tmp_path)
    grid = tmp_path / "grid.toml"
    grid.write_text('"track.transition" = [1.0, 40.0]\n')
    out = tmp_path / "run"
    status = main(["sweep", "--config", str(small), "--grid", str(grid), "--out", str(out)])
    _one_line_error(capsys, status, 2, "'track.transition': 40.0", "more than pi")
    assert not (out / "config.json").exists()


def test_an_arm_lost_after_a_finished_lap_is_a_result_not_an_error(tmp_path, capsys):
    # The exit status says whether the run produced its results (README): a car that spins
    # in lap 2 (here: the plant's friction cut to a fifth early in lap 2) is reported, and
    # the run exits 0 with its laps written, as the sweep does.
    small = _small_toml(tmp_path, "[faults]\nfriction_step_factor = 0.2\n"
                                  "friction_step_lap = 2\nfriction_step_fraction = 0.05\n")
    out = tmp_path / "run"
    assert main(["laps", "--laps", "2", "--config", str(small), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "FAILED: lap 2" in printed
    assert (out / "lap_01.npz").exists() and (out / "metrics.json").exists()


def test_configs_given_again_merge_in_order(tmp_path, capsys):
    # --config twice: the later file's keys replace the earlier's, tables merged key by key
    # (the track of one file and the protocol of another, as in the docs' commands)
    from torchdrift.config import read_tomls

    small = _small_toml(tmp_path)
    tweak = tmp_path / "tweak.toml"
    tweak.write_text("mu = [0.9]\n[protocol]\nmax_steps = 3\n")
    merged = read_tomls([small, tweak])
    assert merged["mu"] == [0.9] and merged["protocol"]["max_steps"] == 3
    assert {k: v for k, v in merged["protocol"].items() if k != "max_steps"} == {
        k: v for k, v in read_tomls([small])["protocol"].items() if k != "max_steps"}
    out = tmp_path / "run"
    assert main(["laps", "--config", str(small), "--config", str(tweak), "--out", str(out)]) == 1
    assert "no lap finished" in _message(capsys.readouterr().err)     # 3 steps: tweak's
    assert json.loads((out / "config.json").read_text())["scenarios"] == [{"mu": 0.9}]


def test_a_run_folder_is_never_mixed_with_an_earlier_run(tmp_path, capsys):
    small = _small_toml(tmp_path, "max_steps = 3\n")          # in [protocol]
    out = tmp_path / "run"
    argv = ["laps", "--laps", "1", "--config", str(small), "--out", str(out)]
    assert main(argv) == 1                      # 3 steps: no lap finished -> not a success
    assert "no lap finished" in _message(capsys.readouterr().err)
    _one_line_error(capsys, main(argv), 2, "earlier run", "--overwrite")
    (out / "lap_01.npz").write_bytes(b"stale")
    (out / "mine.txt").write_text("kept")
    assert main([*argv, "--overwrite"]) == 1
    assert not (out / "lap_01.npz").exists() and (out / "mine.txt").read_text() == "kept"


def test_ctrl_c_writes_what_the_finished_laps_allow(tmp_path, capsys, monkeypatch):
    from torchdrift.sim.closed_loop import ClosedLoop

    original = ClosedLoop._step

    def step_until_lap_2(self, s):
        if int(s.lap[0]) == 2 and s.step > s.lap_start[0] + 3:
            raise KeyboardInterrupt
        original(self, s)

    monkeypatch.setattr(ClosedLoop, "_step", step_until_lap_2)
    out = tmp_path / "run"
    status = main(["laps", "--laps", "3", "--config", str(_small_toml(tmp_path)),
                   "--out", str(out)])
    assert status == 130 and "interrupted" in _message(capsys.readouterr().err)
    rows = list(csv.DictReader(open(out / "laps.csv")))
    assert [r["lap"] for r in rows] == ["1"]
    assert (out / "lateral_error.png").is_file() and (out / "lap_01.npz").is_file()
    assert json.loads((out / "metrics.json").read_text())["scenarios"][0]["failure"] is None
