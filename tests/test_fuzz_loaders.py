"""Fuzzing the loaders of untrusted files (issue 12 item 6): random bytes, truncations and mutations of valid
PLY/OBJ/STL meshes, .npy points and rays, and a model directory's params.npz and config.json. Each case must
give a valid result or a DmfInputError (MeshError for meshes), never another exception, and never hang.

Every case runs under a hypothesis deadline and a SIGALRM guard, so that a hang fails the test instead of
stalling CI; the guard's exception is a BaseException, so that no loader's `except Exception` can swallow it.
"""
import contextlib
import io
import json
import os
import signal
import struct
import threading
import warnings
import zipfile

import jax
import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dmf.errors import DmfInputError, MeshError
from dmf.geometry.mesh import Mesh, MeshWarning, load_mesh
from dmf import inputs
from dmf.inputs import load_points, load_rays
from dmf.model import model_io, network
from dmf.model.training import save_trained_model

pytestmark = pytest.mark.skipif(not hasattr(signal, "SIGALRM"), reason="the hang guard needs POSIX SIGALRM")

EXAMPLES = int(os.environ.get("DMF_FUZZ_EXAMPLES", "100"))  # `make test` runs 25, CI 100; raise it locally to fuzz longer
DEADLINE_MS = 2000
HANG_SECONDS = 10  # well past the deadline: only a case that would never finish reaches it
FUZZ = settings(max_examples=EXAMPLES, deadline=DEADLINE_MS,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
# Small enough to build fast, with every kind of parameter (Fourier B, backbone, four heads, constants).
TINY_NETWORK = network.NetworkConfig(fourier_features=4, width=8, depth=2, head_width=4, head_depth=1)


class Hang(BaseException):
    pass


@contextlib.contextmanager
def hang_guard():
    if threading.current_thread() is not threading.main_thread():  # signals reach the main thread only
        yield
        return

    def expire(signum, frame):
        raise Hang(f"a loader ran for more than {HANG_SECONDS} s")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.alarm(HANG_SECONDS)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def call_loader(load, path, refusal=DmfInputError):
    """load(path), or None where it refused the file with a one-line `refusal`; any other exception escapes."""
    with hang_guard(), warnings.catch_warnings():
        warnings.simplefilter("ignore", MeshWarning)
        try:
            return load(path)
        except refusal as e:
            message = str(e)
            assert message and "\n" not in message, f"not one line: {message!r}"
            return None


@st.composite
def mutated(draw, original: bytes, header: int = 512):
    """original with a few bytes flipped, overwritten, inserted or deleted; half of the positions fall in the
    first `header` bytes, where a parser's structure lives (the rest of a binary file is mostly numbers)."""
    data = bytearray(original)
    for _ in range(draw(st.integers(1, 4))):
        n = len(data)
        if n == 0:
            data += draw(st.binary(min_size=1, max_size=8))
            continue
        i = draw(st.one_of(st.integers(0, min(n, header) - 1), st.integers(0, n - 1)))
        op = draw(st.sampled_from(["flip", "set", "insert", "delete"]))
        if op == "flip":
            data[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "set":
            data[i] = draw(st.sampled_from([0, 0xFF, ord("-"), ord("9"), ord(" "), ord("\n"), draw(st.integers(0, 255))]))
        elif op == "insert":
            data[i:i] = draw(st.binary(min_size=1, max_size=8))
        else:
            del data[i:i + draw(st.integers(1, 8))]
    return bytes(data)


def corruptions(original: bytes):
    """Random bytes, truncations at random offsets, and mutations of `original`."""
    return st.one_of(
        st.binary(max_size=2048),
        st.integers(0, len(original)).map(lambda n: original[:n]),
        mutated(original),
    )


def npy_with_header(data: bytes):
    """.npy files whose header's dtype, order and shape are drawn (sane, wrong and absurd), over `data`."""
    descr = st.sampled_from(["<f4", "<f8", ">f8", "<f2", "<c16", "<i8", "|u1", "|b1", "|O", "<U3", "|V0", "V8",
                             "xx", "", "<f8'", "[('a', '<f8')]"])
    shape = st.one_of(
        st.tuples(st.integers(-2, 40), st.sampled_from([3, 6, 0, -1])),
        st.lists(st.integers(0, 2**62), max_size=3).map(tuple),
        st.sampled_from(["(", "None", "(1.5, 3)", "'x'"]),
    )

    @st.composite
    def build(draw):
        d, s, fortran = draw(descr), draw(shape), draw(st.booleans())
        header = f"{{'descr': {d!r}, 'fortran_order': {fortran}, 'shape': {s}, }}" if not isinstance(s, str) else \
            f"{{'descr': {d!r}, 'fortran_order': {fortran}, 'shape': {s}}}"
        header = header.encode("latin1")
        header += b" " * ((-(10 + len(header) + 1)) % 64) + b"\n"
        body = data[:draw(st.integers(0, len(data)))] if draw(st.booleans()) else data
        return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header + body

    return build()


# ---- valid files, built once ----

def icosphere_files() -> dict[str, bytes]:
    sphere = trimesh.creation.icosphere(subdivisions=1)
    files = {
        "ascii.ply": sphere.export(file_type="ply", encoding="ascii"),
        "binary.ply": sphere.export(file_type="ply", encoding="binary"),
        "mesh.obj": sphere.export(file_type="obj"),
        "mesh.stl": sphere.export(file_type="stl"),
    }
    return {name: data.encode() if isinstance(data, str) else data for name, data in files.items()}


def npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array)
    return buf.getvalue()


class Originals(dict):
    """The valid files by name; a short repr, so that a failing case's report shows the case, not 40 kB."""

    def __repr__(self):
        return f"Originals({', '.join(self)})"


@pytest.fixture(scope="module")
def originals(tmp_path_factory):
    folder = tmp_path_factory.mktemp("originals")
    files = icosphere_files()
    rng = np.random.default_rng(0)
    files["points.npy"] = npy_bytes(rng.uniform(-1, 1, (16, 3)).astype(np.float32))
    directions = rng.normal(size=(16, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    files["rays.npy"] = npy_bytes(np.concatenate([rng.uniform(-2, 2, (16, 3)), directions], axis=1))
    model = folder / "model"
    params = network.init(jax.random.PRNGKey(0), TINY_NETWORK)
    config = {"network": TINY_NETWORK.as_dict(), "preset": "quick", "dim": 3,
              "normalization": {"center": [0.0, 0.0, 0.0], "scale": 1.0}}
    save_trained_model(model, params, config, [], {})
    files["params.npz"] = (model / model_io.PARAMS).read_bytes()
    files["config.json"] = (model / model_io.CONFIG).read_bytes()
    # Each original is valid: the property is about the corruptions, not about a broken fixture.
    for name, data in files.items():
        (folder / name).write_bytes(data)
    for name in ("ascii.ply", "binary.ply", "mesh.obj", "mesh.stl"):
        assert_valid_mesh(call_loader(load_mesh, folder / name, MeshError))
    assert_valid_array(call_loader(load_points, folder / "points.npy"), 3)
    assert call_loader(load_rays, folder / "rays.npy") is not None
    assert_valid_model(call_loader(model_io.load_model, model))
    return Originals(files)


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz")


# ---- what a valid result is ----

def assert_valid_mesh(mesh):
    assert isinstance(mesh, Mesh)
    v, f = mesh.vertices, mesh.faces
    assert v.dtype == np.float64 and v.ndim == 2 and v.shape[1] == 3 and len(v) > 0 and np.all(np.isfinite(v))
    assert f.dtype == np.int64 and f.ndim == 2 and f.shape[1] == 3 and len(f) > 0
    assert f.min() >= 0 and f.max() < len(v)


def assert_valid_array(arr, columns):
    assert isinstance(arr, np.ndarray) and arr.dtype == np.float64
    assert arr.ndim == 2 and arr.shape[1] == columns and len(arr) > 0 and np.all(np.isfinite(arr))


def assert_valid_rays(rays):
    origins, directions = rays
    assert_valid_array(origins, 3)
    assert_valid_array(directions, 3)
    assert len(origins) == len(directions)
    np.testing.assert_allclose(np.linalg.norm(directions, axis=1), 1.0, atol=1e-12)


def assert_valid_model(loaded):
    params, config = loaded
    assert isinstance(config, dict)
    net = network.NetworkConfig.from_dict(config["network"]) if "network" in config else network.config_from_params(params)
    expected = jax.eval_shape(lambda: network.init(jax.random.PRNGKey(0), net))
    assert jax.tree_util.tree_structure(params) == jax.tree_util.tree_structure(expected)
    for leaf, want in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(expected)):
        assert leaf.shape == want.shape and leaf.dtype == want.dtype and bool(np.all(np.isfinite(np.asarray(leaf))))


# ---- the properties ----

def check_mesh(work, name, data):
    path = work / name
    path.write_bytes(data)
    mesh = call_loader(load_mesh, path, MeshError)
    if mesh is not None:
        assert_valid_mesh(mesh)


@pytest.mark.parametrize("name", ["ascii.ply", "binary.ply", "mesh.obj", "mesh.stl"])
@FUZZ
@given(data=st.data())
def test_load_mesh_corrupt(originals, work, name, data):
    check_mesh(work, name, data.draw(corruptions(originals[name]), label="file"))


def npy_cases(original: bytes):
    data_start = 10 + struct.unpack("<H", original[8:10])[0]
    return st.one_of(corruptions(original), npy_with_header(original[data_start:]))


@FUZZ
@given(data=st.data())
def test_load_points_corrupt(originals, work, data):
    path = work / "points.npy"
    path.write_bytes(data.draw(npy_cases(originals["points.npy"]), label="file"))
    points = call_loader(load_points, path)
    if points is not None:
        assert_valid_array(points, 3)


@FUZZ
@given(data=st.data())
def test_load_rays_corrupt(originals, work, data):
    path = work / "rays.npy"
    path.write_bytes(data.draw(npy_cases(originals["rays.npy"]), label="file"))
    rays = call_loader(load_rays, path)
    if rays is not None:
        assert_valid_rays(rays)


def npz_of(arrays: dict) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


@st.composite
def edited_params(draw, original: bytes):
    """A well-formed params.npz whose arrays were edited: one reshaped, retyped, poisoned, dropped or added."""
    with zipfile.ZipFile(io.BytesIO(original)) as zf:
        arrays = {n[:-4]: np.load(io.BytesIO(zf.read(n))) for n in zf.namelist()}
    if draw(st.booleans()):
        # Without its integrity record (as an older dmf wrote it): the edit must then be caught by the checks
        # of the arrays themselves, not by the checksum.
        for member in (inputs.CHECKSUM_MEMBER, inputs.CONFIG_CHECKSUM_MEMBER):
            arrays.pop(member)
    name = draw(st.sampled_from(sorted(n for n in arrays if not n.startswith("__"))))
    edit = draw(st.sampled_from(["reshape", "float64", "int32", "complex", "nan", "inf", "drop", "add", "scalar",
                                 "string", "constant"]))
    a = arrays[name]
    if edit == "reshape":
        arrays[name] = np.zeros(a.shape + (2,), a.dtype) if draw(st.booleans()) else a.reshape(-1)[:max(a.size - 1, 0)]
    elif edit in ("float64", "int32", "complex"):
        arrays[name] = a.astype({"float64": np.float64, "int32": np.int32, "complex": np.complex64}[edit])
    elif edit in ("nan", "inf"):
        arrays[name] = np.full_like(a, np.nan if edit == "nan" else -np.inf)
    elif edit == "drop":
        del arrays[name]
    elif edit == "add":
        arrays[name + "/extra"] = np.zeros(2, np.float32)
    elif edit == "scalar":
        arrays[name] = np.float32(1.0)
    elif edit == "string":
        arrays[name] = np.array("x")
    else:
        arrays["constants/exterior_cap"] = np.float32(draw(st.sampled_from([0.5, 7.0, 3.0000002])))
    return npz_of(arrays)


@st.composite
def edited_config(draw, original: bytes):
    """A config.json with one network or normalisation field set to a drawn JSON value."""
    config = json.loads(original)
    value = draw(st.one_of(st.integers(-3, 10**7), st.sampled_from([0, 1, 2, 3, 4, 8, 16]), st.booleans(), st.none(),
                           st.floats(allow_nan=True), st.text(max_size=3), st.lists(st.integers(0, 3), max_size=3)))
    where = draw(st.sampled_from(["network", "normalization", "top"]))
    if where == "network":
        field = draw(st.sampled_from(sorted(config["network"]) + ["unknown"]))
        config["network"][field] = value
    elif where == "normalization":
        config["normalization"][draw(st.sampled_from(["center", "scale"]))] = value
    else:
        config = draw(st.sampled_from([value, {k: v for k, v in config.items() if k != "network"}, {"network": value}]))
    return json.dumps(config).encode()


@FUZZ
@given(data=st.data())
def test_load_model_corrupt_params(originals, work, data):
    model = work / "model_params"
    model.mkdir(exist_ok=True)
    original = originals["params.npz"]
    params = data.draw(st.one_of(corruptions(original), mutated(original, header=len(original)),
                                 edited_params(original)), label="params.npz")
    (model / model_io.PARAMS).write_bytes(params)
    (model / model_io.CONFIG).write_bytes(originals["config.json"])
    loaded = call_loader(model_io.load_model, model)
    if loaded is not None:
        assert_valid_model(loaded)


@FUZZ
@given(data=st.data())
def test_load_model_corrupt_config(originals, work, data):
    model = work / "model_config"
    model.mkdir(exist_ok=True)
    original = originals["config.json"]
    config = data.draw(st.one_of(corruptions(original), edited_config(original)), label="config.json")
    (model / model_io.PARAMS).write_bytes(originals["params.npz"])
    (model / model_io.CONFIG).write_bytes(config)
    loaded = call_loader(model_io.load_model, model)
    if loaded is not None:
        assert_valid_model(loaded)


# ---- what the fuzzing found, pinned as examples ----

def npy_claiming(shape, data: bytes, descr: str = "<f4") -> bytes:
    header = f"{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}".encode()
    header += b" " * ((-(10 + len(header) + 1)) % 64) + b"\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header + data


@pytest.mark.parametrize("name, data, message", [
    # two coordinates on a vertex line: trimesh returns (n, 2) vertices, which ended in numpy's cross product
    ("mesh.obj", b"v 0 0\nv 1 0\nv 0 1\nf 1 2 3\n", "3-D vertices"),
    ("mesh.obj", b"v 0 0 0\nv 1e300 0 0\nv 0 1 0\nf 1 2 3\n", "beyond"),
    # a binary STL whose triangle count does not fit its size: trimesh's ASCII fallback names a missing module,
    # or, where its optional text-encoding module (charset-normalizer) is installed, reads no triangle
    ("mesh.stl", b"\0" * 80 + struct.pack("<I", 2**32 - 1) + b"\0" * 100, "not a valid STL file|is empty"),
    ("points.npy", npy_claiming((10**12, 3), b"\0" * 48), "truncated or corrupt"),
    ("points.npy", npy_claiming((-4, -3), b"\0" * 48), "negative shape"),
    # a signalling NaN: the float32 -> float64 cast raised numpy's RuntimeWarning (an error under pytest)
    ("points.npy", npy_claiming((1, 3), struct.pack("<3I", 0x7F800001, 0, 0)), "NaN or inf"),
    ("points.npy", npy_claiming((1, 3), b"\0" * 48, "<c16"), "complex"),
])
def test_found_by_fuzzing_files(work, name, data, message):
    path = work / name
    path.write_bytes(data)
    load = load_points if name.endswith(".npy") else load_mesh
    with hang_guard(), pytest.raises(MeshError if load is load_mesh else DmfInputError, match=message):
        load(path)


@pytest.mark.parametrize("edit, message", [
    (lambda p, c: p.pop("heads/sdf/layer_0/w"), "missing heads/sdf/layer_0/w"),
    (lambda p, c: p.update({"backbone/layer_0/b": np.zeros(3, np.float32)}), r"has shape \(3,\)"),
    (lambda p, c: p.update({"backbone/layer_0/b": np.full(8, np.nan, np.float32)}), "NaN or inf"),
    (lambda p, c: p.update({"backbone/layer_0/b": np.zeros(8, np.int32)}), "dtype int32"),
    (lambda p, c: p.update({"constants/exterior_cap": np.float32(5.0)}), "exterior_cap is 5 but config.json says 3"),
    (lambda p, c: c["network"].update(width=16), "needs"),
    (lambda p, c: c["network"].update(head_width=0), "head_width must be an integer"),
    (lambda p, c: c["network"].update(head_depth=None), "head_depth must be an integer"),
    (lambda p, c: c["network"].update(exterior_cap=0.0), "exterior_cap must be > 0"),
    (lambda p, c: c["network"].update(depth=10**6), "depth must be an integer"),
    (lambda p, c: c["network"].update(exterior_cap=6.7e41), "finite float32"),
    (lambda p, c: c["network"].update(typo=1), "config.json: network config: unknown keys 'typo'"),
    (lambda p, c: c.update(network=False), "must be a JSON object"),
    (lambda p, c: c.update(normalization={"center": [0, 0], "scale": 1}), "normalization must be"),
    (lambda p, c: c.update(bounds={"lo": [0, 0], "hi": [1, 1, 1]}), "bounds must be"),
    (lambda p, c: c.update(bounds={"lo": [1, 0, 0], "hi": [0, 1, 1]}), "bounds must be"),
])
def test_found_by_fuzzing_models(originals, work, edit, message):
    """A model directory whose params.npz does not hold config.json's network: one DmfInputError naming the file
    (this ended in a traceback, or loaded, in render, trace, fields and eval)."""
    model = work / "model_edited"
    model.mkdir(exist_ok=True)
    with zipfile.ZipFile(io.BytesIO(originals["params.npz"])) as zf:
        params = {n[:-4]: np.load(io.BytesIO(zf.read(n))) for n in zf.namelist()}
    config = json.loads(originals["config.json"])
    # As a writer without the integrity record would leave them: these edits must be caught by what no longer
    # fits, each with its own message (with the record, the checksum catches them all; see below).
    params.pop(inputs.CHECKSUM_MEMBER), params.pop(inputs.CONFIG_CHECKSUM_MEMBER)
    edit(params, config)
    (model / model_io.PARAMS).write_bytes(npz_of(params))
    (model / model_io.CONFIG).write_text(json.dumps(config))
    with hang_guard(), warnings.catch_warnings(), pytest.raises(DmfInputError, match=message) as raised:
        warnings.simplefilter("ignore", UserWarning)
        model_io.load_model(model)
    assert str(model) in str(raised.value)


def _model_copy(originals, folder, params_edit=None, config_edit=None):
    folder.mkdir(exist_ok=True)
    with zipfile.ZipFile(io.BytesIO(originals["params.npz"])) as zf:
        params = {n[:-4]: np.load(io.BytesIO(zf.read(n))) for n in zf.namelist()}
    config = json.loads(originals["config.json"])
    if params_edit:
        params_edit(params)
    if config_edit:
        config_edit(config)
    (folder / model_io.PARAMS).write_bytes(npz_of(params))
    (folder / model_io.CONFIG).write_text(json.dumps(config))
    return folder


def test_params_checksum_catches_an_edit_that_still_fits(originals, work):
    """A changed weight of the right shape and dtype passes every other check; the checksum does not."""
    def nudge(p):
        p["backbone/layer_0/b"] = p["backbone/layer_0/b"] + np.float32(1e-3)
    model = _model_copy(originals, work / "model_nudged", params_edit=nudge)
    with pytest.raises(DmfInputError, match="do not match their checksum"):
        model_io.load_model(model)


def test_params_belong_to_their_config_json(originals, work):
    """A config.json of another model with the same network (another normalisation) is refused."""
    model = _model_copy(originals, work / "model_swapped",
                        config_edit=lambda c: c["normalization"].update(scale=2.0))
    with pytest.raises(DmfInputError, match="was not saved with this config.json"):
        model_io.load_model(model)
    model_io.load_model(_model_copy(originals, work / "model_same"))


def test_params_without_checksum_load_with_a_warning(originals, work):
    def strip(p):
        p.pop(inputs.CHECKSUM_MEMBER), p.pop(inputs.CONFIG_CHECKSUM_MEMBER)
    model = _model_copy(originals, work / "model_old", params_edit=strip)
    with pytest.warns(UserWarning, match="has no checksum"):
        params, _ = model_io.load_model(model)
    assert "backbone" in params


@pytest.mark.parametrize("data", [b"", b"PK\x03\x04", b"garbage"])
def test_found_by_fuzzing_corrupt_npz(originals, work, data):
    model = work / "model_corrupt"
    model.mkdir(exist_ok=True)
    (model / model_io.PARAMS).write_bytes(data)  # b"" and a bare zip signature raised EOFError, not DmfInputError
    (model / model_io.CONFIG).write_bytes(originals["config.json"])
    with hang_guard(), pytest.raises(DmfInputError, match="params.npz"):
        model_io.load_model(model)
