"""EXR output and input through OpenImageIO, with channels looked up by name.

A render is written as float32 channels

    R G B A Z P.X P.Y P.Z N.X N.Y N.Z trace.iterations trace.hit [ao]

with metadata (camera, tracer, field, dmf version) as string attributes. EXR stores channels in its own
(alphabetical) order, so `read_exr` returns a dict by channel name and never relies on positions.
"""
from __future__ import annotations

import json
import os
from typing import Any, Mapping

import numpy as np
import OpenImageIO as oiio

from dmf import __version__
from dmf.atomic import atomic_path
from dmf.errors import DmfInputError

RENDER_CHANNELS = ("R", "G", "B", "A", "Z", "P.X", "P.Y", "P.Z", "N.X", "N.Y", "N.Z",
                   "trace.iterations", "trace.hit")
METADATA_PREFIX = "dmf:"


def write_exr(path: str | os.PathLike, channels: Mapping[str, Any], metadata: Mapping[str, Any] | None = None) -> None:
    """Write named (H, W) channels as float32 EXR, atomically. Metadata values become string attributes
    (non-strings as JSON) named 'dmf:<key>'."""
    names = list(channels)
    if not names:
        raise DmfInputError("no channels to write")
    planes = [np.asarray(channels[k], np.float32) for k in names]
    shape = planes[0].shape
    if len(shape) != 2 or any(p.shape != shape for p in planes):
        raise DmfInputError(f"EXR channels must all be (H, W); got {[p.shape for p in planes]}")
    pixels = np.ascontiguousarray(np.stack(planes, axis=-1))
    h, w = shape
    spec = oiio.ImageSpec(w, h, len(names), oiio.FLOAT)
    spec.channelnames = tuple(names)
    if "A" in names:
        spec.alpha_channel = names.index("A")
    if "Z" in names:
        spec.z_channel = names.index("Z")
    spec.attribute("compression", "zip")
    for key, value in (metadata or {}).items():
        text = value if isinstance(value, str) else json.dumps(value, default=_json_default)
        spec.attribute(METADATA_PREFIX + key, text)
    spec.attribute(METADATA_PREFIX + "version", __version__)
    with atomic_path(path, suffix=".exr") as tmp:
        _write_image(path, tmp, spec, pixels, "EXR")


def read_exr(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """(channels by name, metadata) of an EXR; metadata values are parsed back from JSON where they can be."""
    if not os.path.exists(path):
        raise DmfInputError(f"no such file: {path}")
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise DmfInputError(f"cannot read {path}: {oiio.geterror()}")
    try:
        spec = inp.spec()
        pixels = inp.read_image(0, 0, 0, spec.nchannels, oiio.FLOAT)
    finally:
        inp.close()
    if pixels is None:
        raise DmfInputError(f"cannot read pixels of {path}")
    pixels = np.asarray(pixels, np.float32).reshape(spec.height, spec.width, spec.nchannels)
    channels = {name: pixels[..., i].copy() for i, name in enumerate(spec.channelnames)}
    metadata: dict[str, Any] = {}
    for attrib in spec.extra_attribs:
        if attrib.name.startswith(METADATA_PREFIX):
            value = attrib.value
            try:
                value = json.loads(value)
            except (TypeError, ValueError):
                pass
            metadata[attrib.name[len(METADATA_PREFIX):]] = value
    return channels, metadata


def render_channels(images, ao: Any | None = None) -> dict[str, np.ndarray]:
    """The standard channels from `dmf.render.Images` (or a mapping with its field names; depth inf on the
    background)."""
    if hasattr(images, "_asdict"):
        images = images._asdict()
    rgb = np.asarray(images["rgb"], np.float32)
    pos = np.asarray(images["position"], np.float32)
    nrm = np.asarray(images["normal"], np.float32)
    hit = np.asarray(images["hit"], bool)
    ch = {"R": rgb[..., 0], "G": rgb[..., 1], "B": rgb[..., 2], "A": hit.astype(np.float32),
          "Z": np.asarray(images["depth"], np.float32),
          "P.X": np.where(hit, pos[..., 0], 0.0), "P.Y": np.where(hit, pos[..., 1], 0.0),
          "P.Z": np.where(hit, pos[..., 2], 0.0),
          "N.X": nrm[..., 0], "N.Y": nrm[..., 1], "N.Z": nrm[..., 2],
          "trace.iterations": np.asarray(images["iterations"], np.float32),
          "trace.hit": hit.astype(np.float32)}
    if ao is not None:
        ch["ao"] = np.asarray(ao, np.float32)
    return {k: np.asarray(v, np.float32) for k, v in ch.items()}


def write_render_exr(path, images, metadata: Mapping[str, Any] | None = None, ao=None) -> None:
    write_exr(path, render_channels(images, ao), metadata)


def write_preview_png(path, rgb: Any, alpha: Any | None = None, exposure: float = 1.0, white: float = 4.0) -> None:
    """A tone-mapped 8-bit PNG of linear RGB, written atomically: extended Reinhard (`white` maps to 1),
    then the sRGB transfer curve."""
    x = np.clip(np.asarray(rgb, np.float64) * exposure, 0.0, None)
    x = x * (1.0 + x / (white * white)) / (1.0 + x)
    x = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    img = np.clip(x, 0, 1)
    if alpha is not None:
        img = np.concatenate([img, np.asarray(alpha, np.float64)[..., None]], axis=-1)
    img8 = np.ascontiguousarray((img * 255 + 0.5).astype(np.uint8))
    h, w, c = img8.shape
    spec = oiio.ImageSpec(w, h, c, oiio.UINT8)
    with atomic_path(path, suffix=".png") as tmp:
        _write_image(path, tmp, spec, img8, "preview")


def _write_image(path, tmp, spec, pixels, what: str) -> None:
    """Write `pixels` to the temporary file `tmp` of atomic output `path`, so that a failure raises (and
    atomic_path discards the file) rather than leaving a short or empty image under `path`.

    Each step's result is checked, and so is the writer's error state after it: OpenImageIO's PNG writer
    reports a failed write (a full disk) only there, returning True from write_image and close."""
    out = oiio.ImageOutput.create(str(tmp))
    if out is None:
        raise DmfInputError(f"cannot create the {what} writer for {path}: {_first_line(oiio.geterror())}")
    try:
        if not out.open(str(tmp), spec) or out.has_error:
            raise DmfInputError(f"cannot open {what} {path} for writing: {_writer_error(out)}")
        if not out.write_image(pixels) or out.has_error:
            raise DmfInputError(f"cannot write {what} {path}: {_writer_error(out)}")
    except BaseException:
        out.close()
        raise
    if not out.close() or out.has_error:
        raise DmfInputError(f"cannot finish {what} {path}: {_writer_error(out)}")


def _writer_error(out) -> str:
    # One line for the CLI: OpenImageIO collects one message per failed block.
    return _first_line(out.geterror()) or _first_line(oiio.geterror()) or "unknown OpenImageIO error"


def _first_line(text: str) -> str:
    return next((line.strip() for line in (text or "").splitlines() if line.strip()), "")


def _json_default(o):
    if hasattr(o, "tolist"):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
