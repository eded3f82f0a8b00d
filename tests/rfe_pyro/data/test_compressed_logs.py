"""A CSV log compressed as loggers and archives keep it (``.csv.gz``, ``.bz2``, ``.xz``, a
``.zip`` of one CSV) reads as the same log uncompressed, whole and in chunks, in any of the
formats the sniffer reads; a file that does not decompress, or is not what its name says,
is refused in one line (found at stop 59: every compressed log was refused, told to be
decompressed by hand)."""

from __future__ import annotations

import bz2
import gzip
import io
import lzma
import zipfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from rfe_pyro.data.csvfiles import CsvFormat, sniff_csv
from rfe_pyro.data.io import is_log_name, load_table, log_format, log_stem
from rfe_pyro.data.logs import iter_log_chunks
from rfe_pyro.data.validation import DataError

REQUIRE = ("kappa", "alpha", "Fz", "Fx", "Fy")
PACK = {".gz": gzip.compress, ".bz2": bz2.compress, ".xz": lzma.compress}


def _csv_bytes(sep: str = ",", decimal: str = ".", encoding: str = "utf-8") -> bytes:
    rng = np.random.default_rng(5)
    n = 30
    fz = rng.uniform(2000, 6000, n)
    kappa, alpha = rng.normal(0, 0.01, n), rng.normal(0, 0.02, n)
    df = pd.DataFrame({"t": np.arange(n) * 0.01, "kappa": kappa, "alpha": alpha, "Fz": fz,
                       "Fx": 15 * fz * kappa, "Fy": -12 * fz * alpha, "mu": 0.6})
    return df.to_csv(index=False, sep=sep, decimal=decimal).encode(encoding)


def _zip(data: bytes, *names: str) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for name in names:
            z.writestr(name, data)
    return buf.getvalue()


def _read_both(path: Path) -> tuple[pd.DataFrame, pd.DataFrame]:
    whole = load_table(path, require=REQUIRE)
    chunks = pd.concat([c.rows for c in iter_log_chunks(path, 7, REQUIRE)],
                       ignore_index=True)
    return whole, chunks


@pytest.mark.parametrize("suffix", [".gz", ".bz2", ".xz", ".zip", ".GZ"])
@pytest.mark.parametrize("layout", ["comma", "semicolon_decimal_comma", "utf16"])
def test_a_compressed_csv_reads_as_the_plain_one(tmp_path: Path, suffix: str,
                                                 layout: str) -> None:
    data = {"comma": lambda: _csv_bytes(),
            "semicolon_decimal_comma": lambda: _csv_bytes(";", ","),
            "utf16": lambda: _csv_bytes(encoding="utf-16")}[layout]()
    plain, packed = tmp_path / "log.csv", tmp_path / f"log.csv{suffix}"
    plain.write_bytes(data)
    packed.write_bytes(_zip(data, "log.csv") if suffix == ".zip"
                       else PACK[suffix.lower()](data))
    for got, want in zip(_read_both(packed), _read_both(plain), strict=True):
        pd.testing.assert_frame_equal(got, want)
    fmt = sniff_csv(packed)
    assert fmt.compression == {".gz": "gzip", ".bz2": "bz2", ".xz": "xz",
                               ".zip": "zip"}[suffix.lower()]
    assert fmt.to_dict()["compression"] == fmt.compression
    assert fmt.describe().endswith(f", {fmt.compression}-compressed")
    assert sniff_csv(plain) == CsvFormat(**{**fmt.__dict__, "compression": None})


def test_names_of_logs_and_their_outputs() -> None:
    assert [log_format(n) for n in ("a.parquet", "a.csv", "a.TXT", "a.csv.gz", "a.zip",
                                    "a.b.csv.xz")] == ["parquet"] + ["csv"] * 5
    names = ("a.parquet", "a.csv", "a.TXT", "a.csv.gz", "a.zip", "a.parquet.gz", "a.tar.gz",
             "a.csv.zst", "a.mf4", "a.dat")
    assert [is_log_name(n) for n in names] == [True] * 5 + [False] * 5
    assert [log_stem(n) for n in ("run3.csv.gz", "run3.csv", "run3.parquet", "run3.zip",
                                  "run.3.CSV.BZ2", ".gz")] == [
        "run3", "run3", "run3", "run3", "run.3", ".gz"]
    for name, says in [("a.parquet.gz", r"a Parquet file compressed again \(\.gz\)"),
                       ("a.tar.gz", r"a tar archive; extract the log"),
                       ("a.csv.zst", r"a compressed file \(\.zst\); decompress it .* read "
                                     r"compressed as \.gz, \.bz2, \.xz, \.zip\)$"),
                       ("a.log", r"unknown format '\.log'; use \.parquet or \.csv \(or a "
                                 r"compressed \.csv: \.csv\.gz"),
                       ("a.MF4", r"a.MF4: an ASAM MDF measurement .*asammdf's MDF\(path\)"
                                 r"\.to_dataframe\(\)\.to_parquet\('log\.parquet'\) \(logs are "
                                 r"read as \.parquet or \.csv\)$"),
                       ("a.xlsx", r"a spreadsheet workbook; save the sheet as CSV"),
                       ("a.feather", r"an Arrow \(Feather\) file; write it as Parquet"),
                       ("a.mat", r"a MATLAB file"), ("a.h5", r"an HDF5 file"),
                       ("a.json", r"a JSON file"), ("a.tdms", r"a NI TDMS file")]:
        with pytest.raises(DataError, match=says):
            log_format(name)


def test_an_mdf_measurement_is_named_by_its_first_bytes(tmp_path: Path) -> None:
    mdf3, text = tmp_path / "drive.dat", tmp_path / "table.dat"
    mdf3.write_bytes(b"MDF     3.30    ")  # an MDF 3 file's identification block
    text.write_text("t kappa alpha\n0 0 0\n")
    with pytest.raises(DataError, match=r"drive.dat: an ASAM MDF measurement"):
        load_table(mdf3)
    with pytest.raises(DataError, match=r"table.dat: unknown format '\.dat'"):
        load_table(text)


def _bad(kind: str) -> tuple[str, bytes, str]:
    """A file named as a compressed log that is not one, and what its refusal says."""
    data = _csv_bytes()
    gz = gzip.compress(data)
    return {
        "cut": ("log.csv.gz", gz[: len(gz) // 2], r"does not decompress as gzip .*damaged "
                                                  r"or cut short, or not what its name says"),
        "flipped": ("log.csv.gz", gz[:40] + bytes([gz[40] ^ 0xFF]) + gz[41:],
                    r"does not decompress as gzip"),
        "not_gzip": ("log.csv.gz", data, r"does not decompress as gzip"),
        "not_xz": ("log.csv.xz", gz, r"does not decompress as xz"),
        "empty_gz": ("log.csv.gz", b"", r"the file is empty|no header"),
        "not_zip": ("log.zip", data, r"does not decompress as zip"),
        "two_csvs": ("log.zip", _zip(data, "a.csv", "b.csv"),
                     r"a ZIP archive is read where it holds one CSV, this one holds a\.csv, "
                     r"b\.csv; extract the log and give it"),
        "no_csv": ("log.zip", _zip(data, "a.xlsx"), r"this one holds a\.xlsx;"),
        "zip_in_gz": ("log.csv.gz", gzip.compress(_zip(data, "a.csv")),
                      r"is a ZIP archive.* \(inside its compression\), not a CSV"),
        "gzip_as_csv": ("log.csv", gz, r"is gzip-compressed \(name it \.csv\.gz to read "
                                       r"it\), not a CSV"),
        "zstd_as_csv": ("log.csv", b"\x28\xb5\x2f\xfd" + data, r"zstd-compressed"),
    }[kind]


@pytest.mark.parametrize("kind", ["cut", "flipped", "not_gzip", "not_xz", "empty_gz",
                                  "not_zip", "two_csvs", "no_csv", "zip_in_gz",
                                  "gzip_as_csv", "zstd_as_csv"])
def test_a_file_that_does_not_decompress_is_refused_in_one_line(tmp_path: Path,
                                                                kind: str) -> None:
    name, data, says = _bad(kind)
    path = tmp_path / name
    path.write_bytes(data)
    for read in (lambda: load_table(path, require=REQUIRE),
                 lambda: list(iter_log_chunks(path, 7, REQUIRE))):
        with pytest.raises(DataError, match=says) as err:
            read()
        assert "\n" not in str(err.value) and str(err.value).startswith(str(path))


def test_a_dataset_folder_of_compressed_splits_is_recorded_and_scored(tmp_path: Path) -> None:
    # rfe train finds train.csv.gz; the run then records the folder's test.csv.gz and meta
    # (until the one home for the split's names, the test split was not recorded, and
    # rfe evaluate said the run records no test data)
    from rfe_pyro.cli.train import _data_file
    from rfe_pyro.data.provenance import record_data

    data = tmp_path / "data"
    data.mkdir()
    for split in ("train", "test"):
        (data / f"{split}.csv.gz").write_bytes(gzip.compress(_csv_bytes()))
    (data / "meta.json").write_text("{}")
    train = _data_file(data)
    assert train == data / "train.csv.gz"
    files = record_data(train, tmp_path / "run")["files"]
    assert Path(files["test"]["path"]).name == "test.csv.gz" and "meta" in files
    (data / "train.parquet").write_bytes(b"")  # a Parquet split first, as ever
    assert _data_file(data) == data / "train.parquet"
