"""The one table of encode options: the Python records and the CLI agree with it."""

from __future__ import annotations

import argparse
import inspect
from dataclasses import fields

import pytest

from wavetex.encoder import vocabulary
from wavetex.encoder.encoding import EncodeOptions
from wavetex.encoder.errors import InputError
from wavetex.encoder.options import (
    ENCODE_OPTIONS,
    EXCLUSIVE,
    add_encode_arguments,
    check_exclusive,
    option_values,
    query_params,
)
from wavetex.encoder.readers import read_dataset

# EncodeOptions fields no front end spells (nodata: spelled as the reader's, see the table)
PYTHON_ONLY = {"color", "nodata"}


def test_the_table_is_the_python_records():
    table = {s.name: s for s in ENCODE_OPTIONS}
    assert len(table) == len(ENCODE_OPTIONS)
    option_fields = {f.name: f.default for f in fields(EncodeOptions)}
    readers = {
        n: p.default
        for n, p in inspect.signature(read_dataset).parameters.items()
        if p.kind is p.KEYWORD_ONLY
    }
    assert {n for n, s in table.items() if not s.reader} == set(option_fields) - PYTHON_ONLY
    assert {n for n, s in table.items() if s.reader} == set(readers)
    for name, spec in table.items():
        expected = readers[name] if spec.reader else option_fields[name]
        assert spec.default == expected, name
        assert spec.help, name
    assert set(EXCLUSIVE) <= set(table)
    assert vocabulary.KINDS == table["kind"].choices
    assert vocabulary.DEFAULT_MAX_WIDTH == table["max_width"].default


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(exit_on_error=False)
    add_encode_arguments(p)
    return p


def test_flags_are_generated_from_the_table():
    p = _parser()
    flags = {a.dest: a for a in p._actions if a.option_strings}  # argparse's own record
    for spec in ENCODE_OPTIONS:
        assert spec.flag in flags[spec.name].option_strings
        assert flags[spec.name].help.startswith(spec.help)
    args = p.parse_args(["--shape", "4x5", "--base-levels", "2", "--target-ratio", "3"])
    reader, options = option_values(args)
    assert reader["shape"] == (4, 5) and options["base_levels"] == 2
    assert options["target_ratio"] == 3.0 and options["lossless"] is False
    EncodeOptions(**options).mode()  # the values build the record


@pytest.mark.parametrize(
    "argv",
    [
        ["--lossless", "--target-ratio", "3"],
        ["--threshold", "1", "--target-psnr", "30"],
        ["--base-levels", "-1"],
        ["--shape", "4;4"],
        ["--quant", "u4"],
        ["--max-width", "0"],
    ],
)
def test_flags_refuse_what_the_schema_refuses(argv, capsys):
    with pytest.raises((SystemExit, argparse.ArgumentError)):
        _parser().parse_args(argv)


def test_exclusive_modes():
    check_exclusive({"threshold": 1.0, "lossless": False})
    with pytest.raises(InputError, match="lossless mode takes no"):
        check_exclusive({"lossless": True, "target_ratio": 2.0})
    with pytest.raises(InputError, match="at most one"):
        check_exclusive({"threshold": 1.0, "target_ratio": 2.0})


def test_query_params_are_the_changed_options_as_text():
    args = _parser().parse_args(["--shape", "4,5", "--channels-last", "--target-psnr", "33"])
    assert query_params(args) == {"shape": "4,5", "channels_last": "true", "target_psnr": "33.0"}
