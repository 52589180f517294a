"""Atomic result files: all or nothing, usual permissions, no process-wide umask changes."""

import os
import stat
from pathlib import Path

import pytest

from drsil_mj.io import atomic_path, write_json, write_text


@pytest.mark.parametrize("mask, mode", [(0o022, 0o644), (0o002, 0o664), (0o027, 0o640), (0o077, 0o600)])
def test_written_files_get_the_permissions_of_the_umask(tmp_path, mask, mode):
    old = os.umask(mask)
    try:
        path = write_text(tmp_path / "a.txt", "hello")
    finally:
        os.umask(old)
    assert path.read_text() == "hello"
    assert stat.S_IMODE(path.stat().st_mode) == mode
    assert [p.name for p in tmp_path.iterdir()] == ["a.txt"]


def test_the_umask_is_never_changed(tmp_path, monkeypatch):
    # os.umask is process-wide: flipping it to read it would race with threads creating files.
    def forbidden(mask):
        raise AssertionError("atomic_path changed the process umask")

    monkeypatch.setattr(os, "umask", forbidden)
    write_json(tmp_path / "b.json", {"x": 1})
    assert (tmp_path / "b.json").read_text() == '{\n  "x": 1\n}\n'


def test_an_interrupted_write_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "summary.json"
    write_text(target, "old")
    with pytest.raises(KeyboardInterrupt):
        with atomic_path(target) as tmp:
            tmp.write_text("half-writ")
            raise KeyboardInterrupt
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["summary.json"]


def test_temporaries_are_unique_and_beside_the_target(tmp_path):
    target = tmp_path / "sub" / "x.npz"
    with atomic_path(target) as a, atomic_path(target) as b:
        assert a != b and a.parent == b.parent == target.parent
        assert a.name.startswith(".x.npz.") and a.suffix == ".npz"
        a.write_bytes(b"a")
        b.write_bytes(b"b")
    assert target.read_bytes() == b"a"  # the outer block finished last
    assert [p.name for p in target.parent.iterdir()] == ["x.npz"]


def test_replacing_a_directory_reports_what_the_earlier_one_had_and_the_new_one_lacks(tmp_path):
    from drsil_mj.stages import replace_directory

    old, new = tmp_path / "out", tmp_path / "new"
    old.mkdir()
    new.mkdir()
    for name in ("summary.json", "mosaic.gif", "mosaic.mp4"):
        (old / name).write_text("old")
    (new / "summary.json").write_text("new")
    (new / "fig.png").write_text("new")
    assert replace_directory(new, old) == ["mosaic.gif", "mosaic.mp4"]
    assert sorted(p.name for p in old.iterdir()) == ["fig.png", "summary.json"]
    assert (old / "summary.json").read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no backup or source left behind
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    assert replace_directory(fresh, tmp_path / "none-yet") == []  # nothing replaced


def test_output_paths_are_checked_before_any_work(tmp_path, monkeypatch):
    from drsil_mj.config import ConfigError
    from drsil_mj.io import check_output_directory, check_output_file

    a_file = tmp_path / "a.txt"
    a_file.write_text("x")
    precious = tmp_path / "thesis"
    precious.mkdir()
    (precious / "notes.txt").write_text("my data")
    earlier = tmp_path / "paper"
    earlier.mkdir()
    (earlier / "summary.json").write_text("{}")
    (earlier / "fig1_linear.png").write_text("")
    # files
    assert check_output_file(tmp_path / "new" / "demos.npz") == tmp_path / "new" / "demos.npz"
    with pytest.raises(ConfigError, match="is a directory; name the file"):
        check_output_file(tmp_path)
    with pytest.raises(ConfigError, match="a.txt is a file, not a directory"):
        check_output_file(a_file / "demos.npz")
    # directories written into
    assert check_output_directory(precious) == precious  # evaluate adds its files beside the others
    with pytest.raises(ConfigError, match="exists and is not a directory"):
        check_output_directory(a_file)
    assert check_output_directory(".") == Path(".")  # evaluate may write into the working directory
    # directories replaced as a whole: an earlier result or an empty one only, never the working directory
    assert check_output_directory(earlier, replaces=True) == earlier
    (tmp_path / "empty").mkdir()
    assert check_output_directory(tmp_path / "empty", replaces=True) == tmp_path / "empty"
    with pytest.raises(ConfigError, match="without a summary.json, so not an earlier result"):
        check_output_directory(precious, replaces=True)
    monkeypatch.chdir(earlier)
    for here_or_above in (earlier, tmp_path, ".", "..", "sub/.."):
        with pytest.raises(ConfigError, match="the current directory or above it"):
            check_output_directory(here_or_above, replaces=True)
    (earlier / "sub" / "deeper").mkdir(parents=True)
    (earlier / "sub" / "summary.json").write_text("{}")
    assert check_output_directory("sub/deeper/..", replaces=True) == earlier / "sub"  # named once resolved
    assert (precious / "notes.txt").read_text() == "my data"
    assert sorted(q.name for q in tmp_path.iterdir()) == ["a.txt", "empty", "paper", "thesis"]  # no probe left


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux's /proc (not writable, even by root)")
def test_an_unwritable_output_is_refused_before_any_work():
    from drsil_mj.config import ConfigError
    from drsil_mj.io import check_output_directory, check_output_file

    with pytest.raises(ConfigError, match=r"--out /proc/x.npz: cannot write in /proc"):
        check_output_file("/proc/x.npz")
    with pytest.raises(ConfigError, match=r"--out /proc/a/b: cannot write in /proc"):
        check_output_directory("/proc/a/b", replaces=True)


def test_a_directory_written_into_must_itself_be_writable(tmp_path, monkeypatch):
    """evaluate adds files to an existing --out: that directory is probed, not only its parent."""
    import tempfile

    from drsil_mj.config import ConfigError
    from drsil_mj.io import check_output_directory

    locked = tmp_path / "locked"
    locked.mkdir()
    mkstemp = tempfile.mkstemp

    def refusing(*args, dir=None, **kw):  # what a read-only directory does (root ignores chmod)
        if Path(dir) == locked:
            raise PermissionError(13, "Permission denied")
        return mkstemp(*args, dir=dir, **kw)

    monkeypatch.setattr(tempfile, "mkstemp", refusing)
    with pytest.raises(ConfigError, match=r"--out .*locked: cannot write in .*locked \(Permission denied\)"):
        check_output_directory(locked)
    assert check_output_directory(tmp_path / "elsewhere") == tmp_path / "elsewhere"
    # and a writable directory is accepted whatever its parent allows (e.g. /scratch/$USER): only it is probed
    mine = locked / "mine"
    mine.mkdir()
    assert check_output_directory(mine) == mine
    with pytest.raises(ConfigError, match="cannot write in .*locked"):  # replaced: built beside it, in locked/
        check_output_directory(mine, replaces=True)


def test_a_run_does_not_replace_another_kind_of_runs_results(tmp_path):
    from drsil_mj.config import ConfigError
    from drsil_mj.io import check_output_directory

    paper = tmp_path / "paper"
    paper.mkdir()
    (paper / "summary.json").write_text("{}")
    (paper / "provenance.json").write_text('{"command": "drsil-mj reproduce --video", "versions": {}}')
    assert check_output_directory(paper, replaces=True, kind="reproduce") == paper
    with pytest.raises(ConfigError, match="holds the results of `drsil-mj reproduce`"):
        check_output_directory(paper, replaces=True, kind="bench")
    assert check_output_directory(paper, replaces=True) == paper  # a caller that names no kind compares none
    # The verb is found on reproduce's default command line (two words) and from an installed script's path.
    for command, made_by, other in (("drsil-mj reproduce", "reproduce", "bench"),
                                    ("/venv/bin/drsil-mj reproduce --n 5", "reproduce", "bench"),
                                    ("drsil-mj bench paper", "bench", "reproduce")):
        (paper / "provenance.json").write_text(f'{{"command": "{command}"}}')
        assert check_output_directory(paper, replaces=True, kind=made_by) == paper
        with pytest.raises(ConfigError, match=f"holds the results of `drsil-mj {made_by}`"):
            check_output_directory(paper, replaces=True, kind=other)
    for unknown in ('{"command": "python my_script.py"}', "not json", '{"no": "command"}',
                    '{"command": "drsil-mj evaluate --out x"}', '{"command": 5}', '["drsil-mj reproduce"]',
                    '{"command": "/opt/bin/old-drsil-mj reproduce"}'):  # another program, named with a prefix
        (paper / "provenance.json").write_text(unknown)  # no verb to go by: an earlier result all the same
        assert check_output_directory(paper, replaces=True, kind="bench") == paper


def test_json_keeps_numpy_scalars_kinds_and_key_order(tmp_path):
    """An np.int64 count stays an integer and an np.bool_ a boolean (not 5.0 and 1.0); keys keep their order."""
    import json

    import numpy as np

    p = write_json(tmp_path / "a.json", {"n": np.int64(5), "rate": np.float32(0.5), "ok": np.bool_(True), "a": 1})
    text = p.read_text()
    assert json.loads(text) == {"n": 5, "rate": 0.5, "ok": True, "a": 1}
    assert '"n": 5,' in text and '"ok": true' in text
    assert list(json.loads(text)) == ["n", "rate", "ok", "a"]


def test_a_temporary_is_never_an_existing_file(tmp_path, monkeypatch):
    """The temporary is created exclusively: a random name that another writer holds is not shared, another is drawn."""
    import secrets

    names = iter(["aaaaaaaa", "aaaaaaaa", "bbbbbbbb"])
    monkeypatch.setattr(secrets, "token_hex", lambda n: next(names))
    target = tmp_path / "x.json"
    with atomic_path(target) as a:
        a.write_text("first")
        with atomic_path(target) as b:  # the same name is drawn again: the next one is taken
            assert b != a and b.read_text() == "" and a.read_text() == "first"
            b.write_text("second")
        assert target.read_text() == "second"
    assert target.read_text() == "first"


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux's /proc (not writable, even by root)")
def test_a_new_directory_is_refused_where_it_cannot_be_made():
    """evaluate's --out is made on the way, so its nearest existing parent is probed before any work."""
    from drsil_mj.config import ConfigError
    from drsil_mj.io import check_output_directory

    with pytest.raises(ConfigError, match=r"--out /proc/a/b: cannot write in /proc"):
        check_output_directory("/proc/a/b")


def test_a_folder_named_summary_json_does_not_make_an_earlier_result(tmp_path):
    from drsil_mj.config import ConfigError
    from drsil_mj.io import check_output_directory

    mine = tmp_path / "mine"
    (mine / "summary.json").mkdir(parents=True)
    (mine / "notes.txt").write_text("my data")
    with pytest.raises(ConfigError, match="without a summary.json, so not an earlier result"):
        check_output_directory(mine, replaces=True)


def test_missing_folders_are_made_on_the_way_to_a_written_file(tmp_path):
    """check_output_file accepts a path below folders that do not exist yet: the write makes all of them."""
    target = tmp_path / "a" / "b" / "c" / "summary.json"
    write_json(target, {"x": 1})
    assert target.read_text() == '{\n  "x": 1\n}\n'
    assert [p.name for p in target.parent.iterdir()] == ["summary.json"]


def test_a_rename_that_fails_leaves_no_temporary(tmp_path):
    """The rename itself can fail (here the target is a non-empty directory): the error reaches the caller, the
    target is left as it was, and the finished temporary is removed, not left beside it."""
    target = tmp_path / "out.json"
    target.mkdir()
    (target / "keep.txt").write_text("mine")
    with pytest.raises(OSError):
        write_text(target, "new")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]
    assert [p.name for p in target.iterdir()] == ["keep.txt"]


def test_a_stage_cache_inside_the_replaced_output_is_refused(tmp_path):
    """The cache would go with the replaced --out (and its files would bar the replacement): the directory itself
    and any folder below it are refused, a sibling or a folder beside it is not."""
    from drsil_mj.config import ConfigError
    from drsil_mj.stages import check_cache_directory

    out = tmp_path / "paper"
    out.mkdir()
    for inside in (out, out / "cache", out / "a" / "b", tmp_path / "x" / ".." / "paper" / "c"):
        with pytest.raises(ConfigError, match="lies inside --out"):
            check_cache_directory(inside, out)
    for beside in (tmp_path / ".cache" / "paper", tmp_path / "paper-cache"):
        assert check_cache_directory(beside, out) == beside


def test_a_stage_cache_is_not_the_current_directory_nor_a_folder_of_other_files(tmp_path, monkeypatch):
    """The stage folders must not land among someone's files (the README says to delete the cache at will): the
    current directory, one above it and a non-empty folder that is not a cache are refused; a new or empty
    folder, and an earlier run's cache (its .lock, or a stage folder alone), are taken."""
    from drsil_mj.config import ConfigError
    from drsil_mj.stages import check_cache_directory
    from drsil_mj.stages import StageCache

    out = tmp_path / "results" / "paper"
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    for here in (".", work, tmp_path):
        with pytest.raises(ConfigError, match="is the current directory or above it"):
            check_cache_directory(here, out)
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match="holds files but is not a stage cache"):
        check_cache_directory(mine, out)
    (tmp_path / "empty").mkdir()
    for ok in (tmp_path / "new", tmp_path / "empty"):
        assert check_cache_directory(ok, out) == ok
    used = tmp_path / "used"
    with StageCache(used, log=lambda m: None).locked() as cache:
        cache.run("demos", {"n": 1}, lambda tmp: (tmp / "x").write_text("x"))
    assert check_cache_directory(used, out) == used
    (used / ".lock").unlink()  # e.g. a cache copied without its dot files: its stage folders say what it is
    assert check_cache_directory(used, out) == used


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="reads /proc/self/fd to name the synced files")
def test_a_result_is_on_disk_before_its_rename_and_the_rename_after(tmp_path, monkeypatch):
    """atomic_path flushes the finished temporary before renaming it onto the target, then the folder that holds
    the new name; replace_directory flushes every file and folder of the new directory before its rename, then
    the parent. So a power cut, not only a crash of the process, leaves the old result or the new one."""
    from drsil_mj.stages import replace_directory

    events = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(os, "fsync", lambda fd: (events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}"))),
                                                 real_fsync(fd))[1])
    monkeypatch.setattr(os, "replace", lambda a, b: (events.append(("replace", str(a), str(b))),
                                                     real_replace(a, b))[1])
    target = tmp_path / "out" / "metrics.json"
    write_json(target, {"a": 1})
    (sync_tmp, tmp), (rename, src, dst), (sync_dir, folder) = events
    assert (sync_tmp, rename, sync_dir) == ("fsync", "replace", "fsync")
    assert tmp == src and Path(src).name.startswith(".metrics.json.") and dst == str(target)
    assert folder == str(target.parent)
    events.clear()
    new = tmp_path / "new"
    (new / "sub").mkdir(parents=True)
    (new / "sub" / "f.txt").write_text("x")
    (new / "g.txt").write_text("y")
    replace_directory(new, tmp_path / "out")
    synced = [e[1] for e in events[:events.index(next(e for e in events if e[0] == "replace"))]]
    assert set(synced) == {str(new), str(new / "sub"), str(new / "sub" / "f.txt"), str(new / "g.txt")}
    assert events[-1] == ("fsync", str(tmp_path)) and (tmp_path / "out" / "sub" / "f.txt").read_text() == "x"
