"""utils/rundir.py: the rules every long run's directory follows (fresh, resume, refusals)."""

from __future__ import annotations

import json

import pytest

from swaap.utils.rundir import RunDirError, differing_fields, fresh_dir, open_run_dir


def _key_of(rec):
    return rec.get("k") if isinstance(rec.get("k"), dict) else None


def _open(path, key, resume=False, **kw):
    return open_run_dir(path, kind="toy", key=key, key_of=_key_of, resume=resume, **kw)


def test_fresh_then_resume_then_refusals(tmp_path):
    d = tmp_path / "run"
    rd = _open(d, {"a": 1, "n": 2})
    assert d.is_dir() and not rd.resumed and rd.record == {}
    rd.write_config({"k": {"a": 1, "n": 2}})
    with pytest.raises(RunDirError, match="pass --resume to continue it"):
        _open(d, {"a": 1, "n": 2})
    again = _open(d, {"a": 1, "n": 2}, resume=True)
    assert again.resumed and again.record == {"k": {"a": 1, "n": 2}}
    with pytest.raises(RunDirError, match=r"other settings \(a\)"):
        _open(d, {"a": 5, "n": 2}, resume=True)
    # an extendable field may change on resume
    assert _open(d, {"a": 1, "n": 9}, resume=True, extendable=("n",)).resumed
    with pytest.raises(RunDirError, match=r"other settings \(a, n\)"):
        _open(d, {"a": 2, "n": 9}, resume=True)


def test_foreign_directories_and_files_are_never_taken(tmp_path):
    d = tmp_path / "other"
    d.mkdir()
    (d / "notes.txt").write_text("mine")
    with pytest.raises(RunDirError, match="not a swaap toy run"):
        _open(d, {"a": 1}, resume=True)
    (d / "config.json").write_text(json.dumps({"something": "else"}))
    with pytest.raises(RunDirError, match="not a swaap toy run"):
        _open(d, {"a": 1}, resume=True)
    assert (d / "notes.txt").read_text() == "mine"
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(RunDirError, match="is a file"):
        _open(f, {"a": 1})


def test_resume_of_a_missing_directory(tmp_path):
    assert not _open(tmp_path / "new", {"a": 1}, resume=True).resumed  # missing_ok
    with pytest.raises(ValueError, match="does not exist"):
        _open(tmp_path / "new2", {"a": 1}, resume=True, missing_ok=False)
    assert not (tmp_path / "new2").exists()


def test_error_class_and_errors_are_both_kinds():
    assert issubclass(RunDirError, FileExistsError) and issubclass(RunDirError, ValueError)


def test_caller_error_class(tmp_path):
    class Mine(ValueError):
        pass

    d = tmp_path / "r"
    _open(d, {"a": 1}).write_config({"k": {"a": 1}})
    with pytest.raises(Mine, match="other settings"):
        _open(d, {"a": 2}, resume=True, error=Mine)


def test_differing_fields_compares_as_json():
    assert differing_fields({"a": (1, 2), "b": 1}, {"a": [1, 2], "b": 1}) == []
    assert differing_fields({"a": 1}, {"b": 1}) == ["a", "b"]
    assert differing_fields({"a": 1, "n": 1}, {"a": 1, "n": 2}, ignore=["n"]) == []


def test_fresh_dir(tmp_path):
    out = fresh_dir(tmp_path / "o", overwrite=False)
    (out / "x").write_text("1")
    with pytest.raises(FileExistsError, match="--overwrite"):
        fresh_dir(out, overwrite=False)
    assert fresh_dir(out, overwrite=True) == out
