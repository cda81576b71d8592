"""Output paths are checked before the work (issue 12): an existing directory, a missing folder, a read-only
folder or a wrong suffix gives one line on stderr naming the argument, exit code 2, and no file. Also the
mode of atomic outputs, a failing image writer, and the tracer and eval arguments that used to end in a
traceback or in a wrong result."""
import contextlib
import os
import pathlib
import shutil
import subprocess
import sys

import numpy as np
import pytest
from training_testing import icosphere_ply

from dmf import atomic
from dmf.cli import main
from dmf.errors import DmfInputError
from dmf.render import exr

RENDER = ["render", "--scene", "torus", "--tracer", "sphere", "--res", "8"]


def _mount_read_only(folder: pathlib.Path) -> bool:
    """Bind-mount `folder` onto itself read-only; False where this machine does not allow mounts."""
    try:
        subprocess.run(["mount", "--bind", str(folder), str(folder)], check=True, capture_output=True)
    except (OSError, subprocess.CalledProcessError):
        return False
    try:
        subprocess.run(["mount", "-o", "remount,bind,ro", str(folder), str(folder)], check=True, capture_output=True)
    except subprocess.CalledProcessError:
        subprocess.run(["umount", str(folder)], check=False)
        return False
    return True


@contextlib.contextmanager
def read_only(folder: pathlib.Path):
    """`folder` made read-only for the duration. Root writes through permission bits, so for root this needs a
    read-only bind mount; where mounting is not allowed the test is skipped with the reason."""
    folder.mkdir(parents=True, exist_ok=True)
    if _mount_read_only(folder):
        try:
            yield folder
        finally:
            subprocess.run(["umount", str(folder)], check=False)
        return
    if os.geteuid() == 0:
        pytest.skip("running as root and `mount` is not allowed here: permission bits do not stop root's writes, "
                    "so a read-only folder cannot be made")
    mode = folder.stat().st_mode
    folder.chmod(0o555)
    try:
        yield folder
    finally:
        folder.chmod(mode)


@pytest.fixture(scope="module")
def trained(tiny_model):
    """(model directory, mesh) of the run's tiny model (conftest): only the commands' checks are under test;
    the tests copy it before changing anything."""
    return tiny_model


@pytest.fixture
def inputs(tmp_path):
    """A work folder with the points and rays the commands read."""
    np.save(tmp_path / "p.npy", np.zeros((4, 3)))
    rays = np.zeros((4, 6))
    rays[:, 0], rays[:, 3] = -3.0, 1.0
    np.save(tmp_path / "r.npy", rays)
    return tmp_path


def _files(root: pathlib.Path) -> set:
    return {p.relative_to(root) for p in root.rglob("*") if p.is_file()}


def _one_error_line(capsys, argument: str) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("dmf: error:") and argument in err[0], err
    return err[0]


# (command, argument, argv builder(work folder, model, mesh, out), a good and a wrong suffix)
FILE_OUTPUTS = {
    "fields --out": ("--out", lambda w, m, s, o: ["fields", "torus", "--points", w / "p.npy", "--out", o], ".npz", ".txt"),
    "trace --out": ("--out", lambda w, m, s, o: ["trace", "--scene", "torus", "--tracer", "sphere", "--rays", w / "r.npy",
                                               "--out", o], ".npz", ".npy"),
    "render --out": ("--out", lambda w, m, s, o: [*RENDER, "--out", o], ".exr", ".png"),
    "render --stats": ("--stats", lambda w, m, s, o: [*RENDER, "--out", w / "r.exr", "--stats", o], ".json", ".txt"),
    "render --preview": ("--preview", lambda w, m, s, o: [*RENDER, "--out", w / "r.exr", "--preview", o], ".png", ".jpg"),
    "proxies --out": ("--out", lambda w, m, s, o: ["proxies", m, "--spheres", "2", "--points", "128", "--out", o],
                      ".json", ".txt"),
}
DIR_OUTPUTS = {
    "ao --out": ("--out", lambda w, m, s, o: ["ao", m, "--mesh", s, "--res", "8", "--samples", "1", "--out", o]),
}
# Commands that write a fixed file into the model directory: (argv builder(model copy, mesh), the file).
MODEL_OUTPUTS = {
    "eval": (lambda m, s: ["eval", m], "eval.json"),
    "ao calibrate": (lambda m, s: ["ao", "calibrate", m, "--mesh", s], "ao.json"),
}
NEEDS_MODEL = {"proxies --out", "ao --out"}


def _run_case(capsys, work, argv, argument):
    before = _files(work)
    capsys.readouterr()
    assert main([str(a) for a in argv]) == 2
    line = _one_error_line(capsys, argument)
    assert _files(work) == before, "an output (or a temporary file) was created"
    return line


@pytest.fixture
def model_of(request):
    """The module's model for the commands that read one (trained only when such a case runs)."""
    def get(name):
        if name in NEEDS_MODEL or name in MODEL_OUTPUTS:
            return request.getfixturevalue("trained")
        return ("unused-model", "unused-mesh")
    return get


@pytest.mark.parametrize("case", ["existing directory", "missing folder", "read-only folder", "wrong suffix"])
@pytest.mark.parametrize("name", list(FILE_OUTPUTS))
def test_file_output_is_checked_first(name, case, inputs, model_of, capsys):
    argument, argv, good, bad = FILE_OUTPUTS[name]
    model, mesh = model_of(name)
    work = inputs
    if case == "existing directory":
        out = work / f"o{good}"
        out.mkdir()
        line = _run_case(capsys, work, argv(work, model, mesh, out), argument)
        assert "directory" in line
    elif case == "missing folder":
        line = _run_case(capsys, work, argv(work, model, mesh, work / "missing" / f"o{good}"), argument)
        assert "does not exist" in line
        assert not (work / "missing").exists()
    elif case == "wrong suffix":
        line = _run_case(capsys, work, argv(work, model, mesh, work / f"o{bad}"), argument)
        assert good in line
    else:
        with read_only(work / "ro") as ro:
            line = _run_case(capsys, work, argv(work, model, mesh, ro / f"o{good}"), argument)
        assert "writ" in line


@pytest.mark.parametrize("case", ["existing file", "missing folder", "read-only folder", "a file inside is a directory"])
@pytest.mark.parametrize("name", list(DIR_OUTPUTS))
def test_dir_output_is_checked_first(name, case, inputs, model_of, capsys):
    argument, argv = DIR_OUTPUTS[name]
    model, mesh = model_of(name)
    work = inputs
    if case == "existing file":
        out = work / "o"
        out.write_text("x")
        line = _run_case(capsys, work, argv(work, model, mesh, out), argument)
        assert "directory" in line and out.read_text() == "x"
    elif case == "missing folder":
        line = _run_case(capsys, work, argv(work, model, mesh, work / "missing" / "o"), argument)
        assert "does not exist" in line
    elif case == "a file inside is a directory":
        (work / "o" / "ao.png").mkdir(parents=True)
        line = _run_case(capsys, work, argv(work, model, mesh, work / "o"), argument)
        assert "ao.png" in line
    else:
        with read_only(work / "ro") as ro:
            line = _run_case(capsys, work, argv(work, model, mesh, ro / "o"), argument)
            assert not (ro / "o").exists()
        assert "writ" in line


@pytest.mark.parametrize("case", ["existing directory", "read-only folder"])
@pytest.mark.parametrize("name", list(MODEL_OUTPUTS))
def test_model_dir_output_is_checked_first(name, case, trained, tmp_path, capsys):
    argv, filename = MODEL_OUTPUTS[name]
    model, mesh = trained
    copy = tmp_path / "m"
    shutil.copytree(model, copy)
    if case == "existing directory":
        (copy / filename).mkdir()
        line = _run_case(capsys, tmp_path, argv(copy, mesh), "MODEL_DIR")
        assert "directory" in line
    else:
        with read_only(copy):
            line = _run_case(capsys, tmp_path, argv(copy, mesh), "MODEL_DIR")
        assert "writ" in line


def test_render_outputs_have_the_usual_mode(tmp_path, capsys):
    paths = [tmp_path / "r.exr", tmp_path / "s.json", tmp_path / "p.png"]
    assert main([*RENDER, "--out", str(paths[0]), "--stats", str(paths[1]), "--preview", str(paths[2])]) == 0
    for path in paths:
        assert path.stat().st_mode & 0o777 == atomic.NEW_FILE_MODE, path
    assert _files(tmp_path) == {p.relative_to(tmp_path) for p in paths}


def _current_umask() -> int:
    old = os.umask(0o077)
    os.umask(old)
    return old


def test_atomic_outputs_get_0666_less_the_umask(tmp_path):
    assert atomic.NEW_FILE_MODE == 0o666 & ~_current_umask()
    atomic.save_text(tmp_path / "t.txt", "x")
    atomic.save_json(tmp_path / "j.json", {"a": 1})
    atomic.save_npz(tmp_path / "a.npz", {"a": np.zeros(2)})
    for name in ("t.txt", "j.json", "a.npz"):
        assert (tmp_path / name).stat().st_mode & 0o777 == 0o666 & ~_current_umask()


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_atomic_mode_follows_the_process_umask(tmp_path, umask, mode):
    """The umask is read once at import: a process started under another umask gets its own mode."""
    # Through a shell rather than preexec_fn: forking this (JAX, multithreaded) process is unsafe.
    code = "import sys; from dmf.atomic import save_text; save_text(sys.argv[1], 'x')"
    subprocess.run(["sh", "-c", f'umask {umask:03o} && exec "$0" -c "$1" "$2"', sys.executable, code,
                    str(tmp_path / "t.txt")], check=True)
    assert (tmp_path / "t.txt").stat().st_mode & 0o777 == mode


def test_check_output_file_unit(tmp_path):
    assert atomic.check_output_file(tmp_path / "a.EXR", "--out", (".exr",)) == tmp_path / "a.EXR"
    with pytest.raises(DmfInputError, match="--x must end in .png"):
        atomic.check_output_file(tmp_path / "a.jpg", "--x", (".png",))
    (tmp_path / "f").write_text("")
    with pytest.raises(DmfInputError, match="not a folder"):
        atomic.check_output_file(tmp_path / "f" / "a.png", "--x")
    assert atomic.check_output_dir(tmp_path / "new", "--out") == tmp_path / "new"
    assert not (tmp_path / "new").exists()
    assert _files(tmp_path) == {pathlib.Path("f")}  # the write probe is removed


class _FailingWriter:
    """An OpenImageIO writer that fails the way the real PNG writer does on a full disk: the file exists,
    write_image and close return True, and only the error state says the pixels were not written."""

    def __init__(self, path):
        self.path = path
        self.has_error = False

    def open(self, path, spec):
        pathlib.Path(path).write_bytes(b"")
        return True

    def write_image(self, pixels):
        self.has_error = True
        return True

    def geterror(self):
        return "Write error at position 0, could only write 0/8192 bytes\nWrite error at position 8192"

    def close(self):
        return True


def test_failing_preview_write_leaves_no_file(tmp_path, monkeypatch):
    monkeypatch.setattr(exr.oiio.ImageOutput, "create", _FailingWriter)
    with pytest.raises(DmfInputError, match="cannot write preview .*Write error at position 0") as e:
        exr.write_preview_png(tmp_path / "p.png", np.ones((4, 4, 3)))
    assert "\n" not in str(e.value)
    assert _files(tmp_path) == set()


def test_failing_preview_in_render_is_one_line(tmp_path, monkeypatch, capsys):
    real_create = exr.oiio.ImageOutput.create
    monkeypatch.setattr(exr.oiio.ImageOutput, "create",
                        lambda path: _FailingWriter(path) if str(path).endswith(".png") else real_create(path))
    assert main([*RENDER, "--out", str(tmp_path / "r.exr"), "--preview", str(tmp_path / "p.png")]) == 2
    # The preview is written after the render, so its progress bar is on stderr too; the one dmf line is the error.
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("dmf:")]
    assert len(lines) == 1 and lines[0].startswith("dmf: error: cannot write preview"), err
    assert "Traceback" not in err
    assert not (tmp_path / "p.png").exists()
    assert not any(p.name.startswith(".p.") for p in tmp_path.iterdir())


def test_full_disk_preview_and_exr_leave_no_file(tmp_path):
    disk = tmp_path / "disk"
    disk.mkdir()
    try:
        subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(disk)], check=True, capture_output=True)
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("`mount` is not allowed here, so a small full disk cannot be made")
    try:
        noise = np.random.default_rng(0).random((256, 256, 3))  # incompressible: well over 64 KiB either way
        with pytest.raises(DmfInputError, match="cannot write preview"):
            exr.write_preview_png(disk / "p.png", noise)
        with pytest.raises(DmfInputError, match="cannot write EXR"):
            exr.write_exr(disk / "x.exr", {"R": noise[..., 0], "G": noise[..., 1]})
        assert list(disk.iterdir()) == []
    finally:
        subprocess.run(["umount", str(disk)], check=False)


@pytest.mark.parametrize("extra, argument", [
    (["--fov", "0"], "--fov"), (["--fov", "-10"], "--fov"), (["--fov", "180"], "--fov"), (["--fov", "nan"], "--fov"),
    (["--max-iterations", str(2**31)], "--max-iterations"), (["--max-iterations", "0"], "--max-iterations"),
    (["--epsilon", "inf"], "--epsilon"), (["--epsilon", "nan"], "--epsilon"), (["--epsilon", "0"], "--epsilon"),
    (["--understep", "nan"], "--understep"), (["--view", "30", "20", "-1"], "--view"),
])
def test_render_arguments_are_one_line(extra, argument, tmp_path, capsys):
    assert main([*RENDER, "--out", str(tmp_path / "r.exr"), *extra]) == 2
    _one_error_line(capsys, argument)
    assert _files(tmp_path) == set()


@pytest.mark.parametrize("extra, argument", [
    (["--max-iterations", str(2**40)], "--max-iterations"), (["--epsilon", "inf"], "--epsilon"),
    (["--t-max", "inf"], "--t-max"),
])
def test_trace_arguments_are_one_line(extra, argument, inputs, capsys):
    before = _files(inputs)
    assert main(["trace", "--scene", "torus", "--tracer", "sphere", "--rays", str(inputs / "r.npy"),
                 "--out", str(inputs / "o.npz"), *extra]) == 2
    _one_error_line(capsys, argument)
    assert _files(inputs) == before


def test_fields_cap_nan_is_one_line(inputs, capsys):
    assert main(["fields", "torus", "--points", str(inputs / "p.npy"), "--out", str(inputs / "o.npz"), "--cap", "nan"]) == 2
    _one_error_line(capsys, "--cap")


def test_eval_resolution_1_keeps_the_good_eval_json(trained, tmp_path, capsys):
    model, _ = trained
    copy = tmp_path / "m"
    shutil.copytree(model, copy)
    (copy / "eval.json").write_text('{"chamfer": 0.01}\n')
    for res in ("1", "7"):
        assert main(["eval", str(copy), "--resolution", res]) == 2
        _one_error_line(capsys, "--resolution")
    assert (copy / "eval.json").read_text() == '{"chamfer": 0.01}\n'


@contextlib.contextmanager
def small_disk(folder: pathlib.Path, size: str):
    """A tmpfs of `size` mounted on `folder`; the test is skipped with the reason where mounting is not allowed."""
    folder.mkdir()
    try:
        subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)], check=True,
                       capture_output=True)
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("`mount` is not allowed here, so a small full disk cannot be made")
    try:
        yield folder
    finally:
        subprocess.run(["umount", str(folder)], check=False)


def _fill(disk: pathlib.Path) -> None:
    """Fill the disk to its last byte."""
    with contextlib.suppress(OSError), open(disk / "filler", "wb", buffering=0) as f:
        while True:
            f.write(b"\0" * 4096)


def test_full_disk_keeps_the_previous_checkpoint_and_model(tmp_path):
    import jax

    from dmf.model import model_io, network, training

    config = training.preset("quick")
    params = network.init(jax.random.PRNGKey(0), config.network)
    newer = network.init(jax.random.PRNGKey(1), config.network)
    state = {"m": np.ones(4096, np.float32)}  # stands in for the solver state: a checkpoint larger than params
    run = training.run_record("torus", config, 0)
    with small_disk(tmp_path / "disk", "1m") as disk:
        checkpoint = disk / training.CHECKPOINT
        training.save_checkpoint(checkpoint, params, state, 10, np.zeros(2, np.uint32), "sgd", run)
        model_io.save_model(disk / "m", params, {"network": config.network.as_dict(), "preset": "quick"})
        before = {p.relative_to(disk): p.read_bytes() for p in disk.rglob("*") if p.is_file()}
        _fill(disk)
        with pytest.raises(DmfInputError, match=f"cannot write {checkpoint}: No space left on device"):
            training.save_checkpoint(checkpoint, newer, state, 20, np.zeros(2, np.uint32), "sgd", run)
        with pytest.raises(DmfInputError, match="cannot write .*params.npz: No space left on device"):
            model_io.save_model(disk / "m", newer, {"network": config.network.as_dict(), "preset": "quick"})
        (disk / "filler").unlink()
        after = {p.relative_to(disk): p.read_bytes() for p in disk.rglob("*") if p.is_file()}
        assert after == before, "a previous file changed, or a temporary file was left behind"
        # and what was kept is still good
        assert training.checkpoint_info(checkpoint)[0] == 10
        loaded, _ = model_io.load_model(disk / "m")
        np.testing.assert_array_equal(model_io.flatten_params(loaded)["backbone/layer_0/w"],
                                      np.asarray(params["backbone"]["layer_0"]["w"]))


@pytest.mark.slow
def test_full_disk_during_training_is_one_line_and_keeps_the_checkpoint(tmp_path, capsys):
    """Room for one checkpoint but not for its successor (the temp file and the old one exist together): the
    run stops at its second checkpoint with one line, the first stays intact, and with room again the same
    command resumes from it and finishes."""
    mesh = icosphere_ply(tmp_path)
    common = ["train", str(mesh), "--preset", "quick", "--steps", "6", "--lbfgs-steps", "0",
              "--checkpoint-every", "2", "--quiet", "--seed", "1"]
    assert main([*common, "--out", str(tmp_path / "sized")]) == 0
    size = (tmp_path / "sized" / "checkpoint.npz").stat().st_size
    with small_disk(tmp_path / "disk", "4m") as disk:
        out = disk / "model"
        stat = os.statvfs(disk)
        with open(disk / "filler", "wb") as f:
            f.write(b"\0" * (stat.f_bavail * stat.f_frsize - int(1.5 * size)))
        capsys.readouterr()
        assert main([*common, "--out", str(out)]) == 2
        err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("dmf:")]
        assert len(err) == 1 and err[0].startswith("dmf: error: cannot write") and "No space left" in err[0], err
        from dmf.model import training
        assert training.checkpoint_info(out / "checkpoint.npz")[0] == 2
        # no temp file, no lock, no model: the checkpoint and the log of the steps it holds
        assert sorted(p.name for p in out.iterdir()) == ["checkpoint.npz", "train_log.csv"]
        (disk / "filler").unlink()
        assert main([*common, "--out", str(out)]) == 0
        assert "resuming step 2 of 6" in capsys.readouterr().err


@pytest.mark.parametrize("failing", ["preview", "stats"])
def test_render_outputs_are_replaced_together(failing, tmp_path, monkeypatch, capsys):
    """A preview or stats write that fails after the EXR is written: no new file, the old ones unchanged."""
    paths = {"out": tmp_path / "r.exr", "preview": tmp_path / "p.png", "stats": tmp_path / "s.json"}
    argv = [*RENDER, "--out", paths["out"], "--preview", paths["preview"], "--stats", paths["stats"]]
    assert main([str(a) for a in argv]) == 0
    old = {k: p.read_bytes() for k, p in paths.items()}
    if failing == "preview":
        real_create = exr.oiio.ImageOutput.create
        monkeypatch.setattr(exr.oiio.ImageOutput, "create",
                            lambda path: _FailingWriter(path) if str(path).endswith(".png") else real_create(path))
    else:
        import dmf.atomic as atomic_module

        def full_disk(path, obj):
            raise DmfInputError(f"cannot write {path}: No space left on device")
        monkeypatch.setattr(atomic_module, "save_json", full_disk)
    capsys.readouterr()
    assert main([str(a) for a in [*argv, "--view", "120", "40"]]) == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("dmf:")]
    assert len(lines) == 1 and lines[0].startswith("dmf: error: cannot write"), lines
    assert str(paths[failing]) in lines[0] and ".tmp" not in lines[0]  # named as the user gave it
    assert {k: p.read_bytes() for k, p in paths.items()} == old
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.png", "r.exr", "s.json"]
