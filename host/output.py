"""Images out through OpenImageIO.

- .exr: float, linear. Channels R G B A Z, then N.x N.y N.z (aov 'normal') and patch u v (aov 'uv').
- .png .tif .tiff: 8-bit sRGB-encoded RGBA. .jpg .jpeg: 8-bit sRGB-encoded RGB.
Metadata: Software, render time, the scene file and the camera (worldToCamera, in OpenEXR's
row-vector convention, focal length in pixels, fov_y, near).
"""
import os

import numpy as np
import OpenImageIO as oiio

FORMATS = {".exr": "float", ".png": "rgba8", ".tif": "rgba8", ".tiff": "rgba8", ".jpg": "rgb8", ".jpeg": "rgb8"}


def _srgb8(color):
    """Linear float RGB -> sRGB-encoded values in [0, 1] (OpenImageIO's colour conversion)."""
    buf = oiio.ImageBuf(np.ascontiguousarray(np.clip(color, 0.0, None), dtype=np.float32))
    out = oiio.ImageBufAlgo.colorconvert(buf, "linear", "sRGB")
    if out.has_error:
        raise RuntimeError(f"OpenImageIO colour conversion failed: {out.geterror()}")
    return np.clip(out.get_pixels(oiio.FLOAT), 0.0, 1.0)


def write_image(path, result, aovs=None):
    """Write a RenderResult to `path`; the extension picks the format. `aovs` (default: those the
    render made) selects the extra EXR channels. Raises ValueError for an unknown extension and
    OSError when the file cannot be written."""
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    kind = FORMATS.get(ext)
    if kind is None:
        raise ValueError(f"{path}: unsupported image format {ext or '(none)'!r} "
                         f"(use one of {', '.join(FORMATS)})")
    aovs = result.aovs if aovs is None else tuple(aovs)
    if kind == "float":
        planes = [result.color, result.alpha[..., None], result.z[..., None]]
        names = ["R", "G", "B", "A", "Z"]
        if "normal" in aovs:
            if result.normal is None:
                raise ValueError(f"{path}: aov 'normal' was not rendered (render with aovs=('normal',))")
            planes.append(result.normal)
            names += ["N.x", "N.y", "N.z"]
        if "uv" in aovs:
            if result.uv is None:
                raise ValueError(f"{path}: aov 'uv' was not rendered (render with aovs=('uv',))")
            planes += [result.patch[..., None].astype(np.float32), result.uv]
            names += ["patch", "u", "v"]
        pixels = np.ascontiguousarray(np.concatenate(planes, axis=-1), dtype=np.float32)
    else:
        planes = [_srgb8(result.color)]
        if kind == "rgba8":
            planes.append(result.alpha[..., None])
        pixels = np.ascontiguousarray(np.concatenate(planes, axis=-1), dtype=np.float32)
        names = ["R", "G", "B", "A"][: pixels.shape[-1]]

    buf = oiio.ImageBuf(pixels)
    spec = buf.specmod()
    spec.channelnames = tuple(names)
    if "A" in names:
        spec.alpha_channel = names.index("A")
    if "Z" in names:
        spec.z_channel = names.index("Z")
    _metadata(spec, result, kind)
    if kind == "float":
        spec.attribute("compression", "zip")
        spec.attribute("oiio:ColorSpace", "lin_rec709")
    else:
        spec.attribute("oiio:ColorSpace", "sRGB")
        buf.set_write_format(oiio.UINT8)
    if not buf.write(path):
        raise OSError(f"{path}: cannot write: {buf.geterror() or oiio.geterror()}")


def _metadata(spec, result, kind):
    from . import __version__
    stats = result.stats
    spec.attribute("Software", f"patchcl {__version__}")
    spec.attribute("patchcl:render_ms", float(stats.total_ms))
    spec.attribute("patchcl:device", stats.device)
    if result.scene_path:
        spec.attribute("patchcl:scene", str(result.scene_path))
    view = result.view
    spec.attribute("patchcl:focal_px", float(view.focal_px))
    spec.attribute("patchcl:near", float(view.near))
    if kind == "float":
        # OpenEXR's matrices act on row vectors: the transpose of our column-vector matrix.
        spec.attribute("worldToCamera", oiio.TypeDesc("matrix"),
                       tuple(float(x) for x in view.camera_from_world.T.reshape(-1)))
