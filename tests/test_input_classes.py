"""The table of issue 12: each class of bad input, for every command that takes it, ends in one line on stderr
(`dmf: error: ...` naming the file or argument), exit code 2, and no output or temporary file.

Rows are (class, command); a class is a way of breaking one kind of input (a model directory, a mesh, a points
or rays file), a command is every CLI entry point that reads that kind. The model is trained once per run
(conftest.tiny_model: only the checks are under test); each case breaks a copy of it. The fast tier runs each
class and each command once (tiers.diagonal_cases), the slow tier the whole table.
"""
import json
import pathlib
import shutil

import numpy as np
import pytest
from tiers import diagonal_cases

from dmf import atomic, inputs
from dmf.cli import main
from dmf.model import model_io


@pytest.fixture(scope="module")
def good(tiny_model):
    """(model directory, mesh) of the run's tiny trained model; tests copy it before breaking anything."""
    return tiny_model


def _params(model):
    arrays = atomic.load_npz(model / model_io.PARAMS)
    return {k: v for k, v in arrays.items() if not k.startswith("__")}


def _resave(model, params, with_checksum=True):
    """params.npz rewritten with these arrays, its checksum recomputed (so that the check under test is the one
    that must catch the edit) or left out (as an older dmf wrote it)."""
    config = json.loads((model / model_io.CONFIG).read_text())
    arrays = inputs.with_checksum(params, config) if with_checksum else params
    atomic.save_npz(model / model_io.PARAMS, arrays)


def _nan_params(model):
    p = _params(model)
    name = sorted(k for k in p if not k.startswith("constants/"))[0]
    p[name] = np.full_like(p[name], np.nan)
    _resave(model, p)


def _wrong_shape(model):
    p = _params(model)
    name = sorted(k for k in p if not k.startswith("constants/"))[0]
    p[name] = np.zeros(p[name].shape + (2,), p[name].dtype)
    _resave(model, p)


def _missing_array(model):
    p = _params(model)
    del p[sorted(p)[0]]
    _resave(model, p)


def _edited_weight(model):
    arrays = atomic.load_npz(model / model_io.PARAMS)
    name = sorted(k for k in arrays if not k.startswith("__") and not k.startswith("constants/"))[0]
    arrays[name] = arrays[name] + np.float32(1e-3)  # the stored checksum is kept: it no longer matches
    atomic.save_npz(model / model_io.PARAMS, arrays)


def _other_config(model):
    config = json.loads((model / model_io.CONFIG).read_text())
    config["normalization"]["scale"] *= 2.0
    (model / model_io.CONFIG).write_text(json.dumps(config))


def _garbage_params(model):
    (model / model_io.PARAMS).write_bytes(b"PK\x03\x04 these are not arrays")


def _truncated_params(model):
    data = (model / model_io.PARAMS).read_bytes()
    (model / model_io.PARAMS).write_bytes(data[: len(data) // 2])


def _bad_config_json(model):
    (model / model_io.CONFIG).write_text('{"network": ')


def _no_params(model):
    (model / model_io.PARAMS).unlink()


# class -> (how a copy of the good model is broken, a phrase the one error line must hold)
MODEL_CLASSES = {
    "NaN parameters": (_nan_params, "NaN or inf"),
    "wrong shape": (_wrong_shape, "has shape"),
    "missing array": (_missing_array, "missing"),
    "edited weight (checksum)": (_edited_weight, "checksum"),
    "config.json of another model": (_other_config, "not saved with this config.json"),
    "garbage params.npz": (_garbage_params, "cannot read"),
    "truncated params.npz": (_truncated_params, "cannot read"),
    "corrupt config.json": (_bad_config_json, "cannot read the model"),
    "not a model directory": (_no_params, "not a model directory"),
}
# command -> argv builder(model, mesh, work folder); each reads a model directory.
MODEL_COMMANDS = {
    "render": lambda m, s, w: ["render", "--model", m, "--tracer", "sphere", "--res", "8", "--out", w / "r.exr"],
    "trace": lambda m, s, w: ["trace", "--model", m, "--tracer", "sphere", "--rays", w / "r.npy", "--out", w / "t.npz"],
    "fields": lambda m, s, w: ["fields", m, "--points", w / "p.npy", "--out", w / "f.npz"],
    "eval": lambda m, s, w: ["eval", m],
    "proxies": lambda m, s, w: ["proxies", m, "--spheres", "2", "--points", "128", "--out", w / "x.json"],
    "ao": lambda m, s, w: ["ao", m, "--mesh", s, "--res", "8", "--samples", "1", "--out", w / "ao"],
    "ao calibrate": lambda m, s, w: ["ao", "calibrate", m, "--mesh", s],
}


def _work(tmp_path):
    work = tmp_path / "work"
    work.mkdir()
    np.save(work / "p.npy", np.zeros((4, 3)))
    rays = np.zeros((4, 6))
    rays[:, 0], rays[:, 3] = -3.0, 1.0
    np.save(work / "r.npy", rays)
    return work


def _files(root: pathlib.Path) -> dict:
    return {p.relative_to(root): p.read_bytes() for p in root.rglob("*") if p.is_file()}


def _refused(capsys, argv, roots, phrase):
    before = [_files(r) for r in roots]
    capsys.readouterr()
    assert main([str(a) for a in argv]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [line for line in err.strip().splitlines() if not line.startswith("dmf: warning:")]
    assert len(lines) == 1 and lines[0].startswith("dmf: error:"), err
    assert phrase in lines[0], lines[0]
    assert [_files(r) for r in roots] == before, "an output, a temporary file or an input changed"
    return lines[0]


@pytest.mark.parametrize("case,command", diagonal_cases(MODEL_CLASSES, MODEL_COMMANDS))
def test_a_broken_model_is_refused_by_every_command(case, command, good, tmp_path, capsys):
    model, mesh = good
    copy = tmp_path / "model"
    shutil.copytree(model, copy)
    breaks, phrase = MODEL_CLASSES[case]
    breaks(copy)
    work = _work(tmp_path)
    line = _refused(capsys, MODEL_COMMANDS[command](copy, mesh, work), [copy, work], phrase)
    assert str(copy) in line


def _write(name, data):
    def make(work):
        path = work / name
        path.write_bytes(data) if isinstance(data, bytes) else path.write_text(data)
        return path
    return make


def _nan_vertex_ply(work):
    path = work / "nan.ply"
    path.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
                    "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 nan\n0 1 0\n3 0 1 2\n")
    return path


MESH_CLASSES = {
    "missing file": (lambda work: work / "absent.ply", "absent.ply"),
    "empty file": (_write("empty.ply", b""), "empty.ply"),
    "garbage": (_write("garbage.ply", b"ply\nformat ascii 1.0\nthis is not a mesh\n"), "garbage.ply"),
    "NaN vertex": (_nan_vertex_ply, "nan.ply"),
}
# command -> argv builder(mesh, model, work); each reads a mesh.
MESH_COMMANDS = {
    "train": lambda s, m, w: ["train", s, "--out", w / "trained", "--preset", "quick", "--steps", "2"],
    "fields": lambda s, m, w: ["fields", s, "--points", w / "p.npy", "--out", w / "f.npz"],
    "render --mesh": lambda s, m, w: ["render", "--mesh", s, "--grid", "8", "--tracer", "sphere", "--res", "8",
                                      "--out", w / "r.exr"],
    "trace --mesh": lambda s, m, w: ["trace", "--mesh", s, "--grid", "8", "--tracer", "sphere", "--rays", w / "r.npy",
                                     "--out", w / "t.npz"],
    "eval --source": lambda s, m, w: ["eval", m, "--source", s],
    "ao --mesh": lambda s, m, w: ["ao", m, "--mesh", s, "--res", "8", "--samples", "1", "--out", w / "ao"],
    "proxies --mesh": lambda s, m, w: ["proxies", m, "--mesh", s, "--spheres", "2", "--points", "128",
                                       "--out", w / "x.json"],
}


@pytest.mark.parametrize("case,command", diagonal_cases(MESH_CLASSES, MESH_COMMANDS))
def test_a_bad_mesh_is_refused_by_every_command(case, command, good, tmp_path, capsys):
    model, _ = good
    work = _work(tmp_path)
    make, phrase = MESH_CLASSES[case]
    mesh = make(work)
    _refused(capsys, MESH_COMMANDS[command](mesh, model, work), [work, model], phrase)


def _npy(array_of):
    """A builder writing array_of(columns): the class in the shape each command reads (3 or 6 columns)."""
    def make(work, columns):
        np.save(work / "bad.npy", array_of(columns))
        return work / "bad.npy"
    return make


def _pickled(work, columns):
    np.save(work / "bad.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    return work / "bad.npy"


ARRAY_CLASSES = {
    "complex": (_npy(lambda c: np.zeros((4, c), np.complex64)), "complex"),
    "NaN": (_npy(lambda c: np.full((4, c), np.nan)), "NaN or inf"),
    "wrong columns": (_npy(lambda c: np.zeros((4, c - 1))), "must be a non-empty"),
    "empty": (_npy(lambda c: np.zeros((0, c))), "must be a non-empty"),
    "strings": (_npy(lambda c: np.array([["a"] * c])), "numeric"),
    "pickled objects": (_pickled, "Python objects"),
    "missing file": (lambda work, columns: work / "absent.npy", "not found"),
}
# command -> (columns, argv builder(array, model, work))
ARRAY_COMMANDS = {
    "fields --points (scene)": (3, lambda a, m, w: ["fields", "torus", "--points", a, "--out", w / "f.npz"]),
    "fields --points (model)": (3, lambda a, m, w: ["fields", m, "--points", a, "--out", w / "f.npz"]),
    "trace --rays (scene)": (6, lambda a, m, w: ["trace", "--scene", "torus", "--tracer", "sphere", "--rays", a,
                                                 "--out", w / "t.npz"]),
    "trace --rays (model)": (6, lambda a, m, w: ["trace", "--model", m, "--tracer", "medial", "--rays", a,
                                                 "--out", w / "t.npz"]),
}


@pytest.mark.parametrize("case,command", diagonal_cases(ARRAY_CLASSES, ARRAY_COMMANDS))
def test_a_bad_points_or_rays_file_is_refused(case, command, good, tmp_path, capsys):
    model, _ = good
    work = _work(tmp_path)
    make, phrase = ARRAY_CLASSES[case]
    columns, argv = ARRAY_COMMANDS[command]
    _refused(capsys, argv(make(work, columns), model, work), [work, model], phrase)


def test_non_unit_ray_directions_are_refused(good, tmp_path, capsys):
    work = _work(tmp_path)
    rays = np.zeros((4, 6))
    rays[:, 3] = 2.0
    np.save(work / "bad.npy", rays)
    _refused(capsys, ["trace", "--scene", "torus", "--tracer", "sphere", "--rays", work / "bad.npy",
                      "--out", work / "t.npz"], [work], "unit vectors")
