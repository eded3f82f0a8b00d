from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from rfe_pyro.cli import main

INPUTS = ["Fz_N", "kappa", "alpha_rad", "gamma_rad", "Vx_mps", "LMUX", "LMUY"]


def test_tire_csv_roundtrip_matches_golden(tire_path, golden, tmp_path: Path) -> None:
    src = tmp_path / "in.csv"
    golden[INPUTS].iloc[::50].to_csv(src, index=False)
    out = tmp_path / "out.csv"
    assert main(["tire", str(tire_path), "--inputs", str(src), "--out", str(out)]) == 0
    res = pd.read_csv(out)
    assert list(res.columns) == INPUTS + ["Fx_N", "Fy_N", "Mz_Nm", "mux", "muy", "clamped"]
    ref = golden.iloc[::50]
    np.testing.assert_allclose(res.Fy_N, ref.Fy_N, atol=1e-6)


def test_lmu_columns_default_to_one(tire_path, golden, tmp_path: Path) -> None:
    src = tmp_path / "in.csv"
    golden[INPUTS[:5]].iloc[:3].to_csv(src, index=False)
    out = tmp_path / "out.csv"
    assert main(["tire", str(tire_path), "--inputs", str(src), "--out", str(out)]) == 0
    assert (pd.read_csv(out).LMUX == 1).all()


@pytest.mark.parametrize(
    ("row", "col", "value", "message"),
    [
        (2, "kappa", "nan", r"row 3, column 'kappa'.*not a finite number"),
        (0, "Fz_N", "-5", r"row 1, column 'Fz_N'.*must be > 0"),
        (1, "alpha_rad", "abc", r"row 2, column 'alpha_rad'.*not a finite number"),
    ],
)
def test_bad_row_is_named_and_nothing_written(tire_path, golden, tmp_path: Path, capsys,
                                              row: int, col: str, value: str,
                                              message: str) -> None:
    df = golden[INPUTS].iloc[:5].astype(object)
    df.loc[df.index[row], col] = value
    src = tmp_path / "bad.csv"
    df.to_csv(src, index=False)
    out = tmp_path / "out.csv"
    assert main(["tire", str(tire_path), "--inputs", str(src), "--out", str(out)]) == 2
    assert not out.exists()
    assert list(tmp_path.iterdir()) == [src]
    import re

    assert re.search(message, capsys.readouterr().err)


def test_missing_column_is_named(tire_path, golden, tmp_path: Path, capsys) -> None:
    src = tmp_path / "bad.csv"
    golden[["Fz_N", "kappa", "gamma_rad", "Vx_mps"]].to_csv(src, index=False)
    assert main(["tire", str(tire_path), "--inputs", str(src), "--out",
                 str(tmp_path / "o.csv")]) == 2
    assert "missing column(s) 'alpha_rad'" in capsys.readouterr().err


def test_plot(tire_path, tmp_path: Path) -> None:
    out = tmp_path / "curves.png"
    assert main(["tire", str(tire_path), "--plot", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_nothing_to_do_is_an_error(tire_path, capsys) -> None:
    assert main(["tire", str(tire_path)]) == 2
    assert "--inputs" in capsys.readouterr().err


def test_clamped_inputs_are_flagged(tmp_path: Path, capsys) -> None:
    src = tmp_path / "in.csv"
    src.write_text("Fz_N,kappa,alpha_rad,gamma_rad,Vx_mps\n4000,0.01,0.01,0,10\n1e9,0.01,0,0,10\n")
    out = tmp_path / "out.csv"
    assert main(["tire", "--inputs", str(src), "--out", str(out)]) == 0
    assert "1 row(s) had inputs outside" in capsys.readouterr().out
    res = pd.read_csv(out)
    assert res["clamped"].tolist() == [0, 1]
    assert res["Fz_N"].iloc[1] == 1e9  # written back as given, flagged
