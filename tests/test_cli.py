import csv

from torchdrift.cli import main


def test_equilibria_command_writes_csv_and_figure(tmp_path):
    assert main(["equilibria", "--points", "6", "--out", str(tmp_path)]) == 0
    rows = list(csv.DictReader(open(tmp_path / "equilibria.csv")))
    assert len(rows) == 6 and all(r["converged"] == "True" for r in rows)
    assert float(rows[0]["V_mps"]) == __import__("pytest").approx(13.715, abs=1e-3)
    assert (tmp_path / "equilibria.png").stat().st_size > 10_000
