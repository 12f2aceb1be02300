"""RenderMan Interface Bytestream (ASCII RIB) input: a subset, read into the JSON scene's form and
validated by the scene reader (host/scene.py), so that a RIB file and its equivalent JSON scene
give the same Scene and the same image.

    frames = read_rib("scene.rib")      # [RibFrame], one per FrameBegin (or one WorldBegin/End)
    scene = frames[0].scene              # a validated Scene

Space: a RIB scene's world is RenderMan's camera space made right-handed, (x, y, z) -> (x, y, -z):
every patch is transformed by F @ CTM (CTM: object to RenderMan camera, F = diag(1, 1, -1)), the
lights alike, and the camera sits at the origin looking down -z with y up. The normals in the
outputs are in that space. docs/scene-format.md, "RIB input", lists what each request becomes.

Errors (RibError, a SceneError): file, line and reason. Requests outside the subset are skipped
with one RibWarning (a SceneWarning) naming the request and its line.
"""
import io
import math
import os
import re
import warnings
from dataclasses import dataclass, field

import numpy as np

from .bases import BASES, BasisError, patch_count
from .scene import SceneError, SceneWarning, _rotation, _unit, scene_from_dict

FLIP = np.diag([1.0, 1.0, -1.0, 1.0])  # RenderMan's left-handed camera space -> ours
MAX_ARCHIVE_DEPTH = 16
SKIPPED = {"ShadingRate", "Option", "Attribute", "Hider", "Displacement", "Atmosphere", "Interior", "Exterior",
           "MakeTexture", "Illuminate", "Shutter", "PixelVariance", "Quantize", "ColorSamples",
           "DepthOfField", "Imager", "RelativeDetail", "ShadingInterpolation", "Matte", "Bound", "Detail",
           "DetailRange", "GeometricApproximation", "TextureCoordinates", "Sphere", "Cylinder", "Cone",
           "Disk", "Torus", "Paraboloid", "Hyperboloid", "Polygon", "GeneralPolygon", "PointsPolygons",
           "PointsGeneralPolygons", "NuPatch", "TrimCurve", "SubdivisionMesh", "Curves", "Points", "Blobby",
           "Procedural", "Geometry", "SolidBegin", "SolidEnd", "MotionBegin", "MotionEnd", "CropWindow",
           "AreaLightSource", "Perspective", "Skew", "CoordSysTransform",
           "MakeLatLongEnvironment", "MakeCubeFaceEnvironment", "ArchiveRecord", "Camera", "Deformation",
           "ErrorHandler", "ReadArchiveBegin", "Resource", "ResourceBegin", "ResourceEnd", "System",
           "ScopedCoordinateSystem", "EditBegin", "EditEnd", "IfBegin", "IfEnd", "Else", "ElseIf"}
NO_ARGUMENTS = {"WorldBegin", "WorldEnd", "AttributeBegin", "AttributeEnd", "TransformBegin", "TransformEnd",
                "FrameEnd", "ObjectEnd", "Identity", "ReverseOrientation"}
REVERSED = {"outside": "inside", "inside": "outside", "lh": "rh", "rh": "lh"}
FILTERS = {"box": "box", "triangle": "triangle", "gaussian": "gaussian", "catmull-rom": "catmull-rom",
           "separable-catmull-rom": "catmull-rom", "mitchell": "mitchell", "lanczos": "lanczos",
           "sinc": "lanczos"}
SURFACES = ("constant", "matte", "plastic", "paintedplastic", "metal")
RIB_CHANNELS = {"rgb": ("R", "G", "B"), "rgba": ("R", "G", "B", "A"), "z": ("Z",), "rgbz": ("R", "G", "B", "Z"),
                "rgbaz": ("R", "G", "B", "A", "Z")}
_SPACE = r'(?:\s+|#[^\n]*)*'   # whitespace and comments, taken with the token after them
_NUMBER = r'[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?'
_NUMBER_START = frozenset("0123456789+-.")
_NUMBER_BYTES = b"0123456789eE+-. "
_BLANKS = bytes.maketrans(b"\t\n\r\f\v", b"     ")
# (the space before, a token, else the one character that begins no token, else the end): a string,
# an array of numbers only, "[", "]", a number (not followed by a name's character), a name
_SCAN = re.compile('(' + _SPACE + r')(?:("(?:[^"\\]|\\.)*"|\[[^\]\["#]*\]|\[|\]|' + _NUMBER
                   + r'(?![A-Za-z_0-9.])|[A-Za-z_][A-Za-z0-9_]*)|(\S)|\Z)')   # \Z: the space at the end


class RibError(SceneError):
    """Malformed RIB: file, line and reason."""


class RibWarning(SceneWarning):
    """A RIB request outside the subset, skipped (or a value approximated): file, line, what."""


@dataclass
class RibFrame:
    """One frame of a RIB file: its number (FrameBegin's, else 1), its scene (validated when read;
    `scene` builds it again where it names shadow maps, which earlier frames may write), the
    displays [(name, type, mode)] it asks for, names relative to the current folder, the map from
    the RIB's world to the scene's (FLIP @ world-to-camera), and the MakeShadow requests
    [(source, target, where)] to carry out before it renders."""
    number: int
    doc: dict
    path: str
    displays: list = field(default_factory=list)
    ours_from_rib: object = None
    make_shadows: list = field(default_factory=list)
    _scene: object = None

    @property
    def scene(self):
        if self._scene is None:
            self._scene = _build(self.doc, self.path, self.doc.get("_names", []))
        return self._scene


def _build(doc, path, names):
    """scene_from_dict on a frame's document, its errors named by the RIB line of the object."""
    doc = {k: v for k, v in doc.items() if k != "_names"}
    try:
        return scene_from_dict(doc, path=path, base_dir=os.path.dirname(path))
    except SceneError as e:   # named by the request's line where it is an object's
        m = re.search(r"objects\[(\d+)\](\.\S+)?: (.*)", str(e))
        if not m:
            raise RibError(f"{path}: {str(e).split(': ', 1)[-1]}") from None
        raise RibError(f"{names[int(m.group(1))]}: {m.group(3)}") from None


def tokens(text, path):
    """(kind, value, line) for each token: 'req' a request name, 'str', 'num', 'arr' (an array of
    numbers only, its values), '[' and ']' (an array holding strings)."""
    out, pos, starts, bodies = [], 0, [], []
    for space, tok, junk in _SCAN.findall(text):   # one C pass over the text; every character is in a match
        pos += len(space)
        if not tok and not junk:   # the end (a comment there taken whole, not read as tokens)
            continue
        if junk:
            raise RibError(f"{path}:{text.count(chr(10), 0, pos) + 1}: unexpected {junk!r}")
        starts.append(pos)
        c = tok[0]
        if c == '"':
            v = tok[1:-1]
            if "\\" in v:
                v = re.sub(r"\\(.)", lambda e: {"n": "\n", "t": "\t"}.get(e.group(1), e.group(1)), v)
            out.append(("str", v))
        elif c == "[":
            if len(tok) > 1:   # an array without strings: its numbers converted with every other's, below
                out.append(("arr", len(bodies)))
                bodies.append((tok[1:-1], pos + 1))
            else:
                out.append(("[", None))
        elif c == "]":
            out.append(("]", None))
        elif c in _NUMBER_START:
            out.append(("num", float(tok)))
        else:
            out.append(("req", tok))
        pos += len(tok)
    arrays = _arrays(bodies, text, path)
    newlines = np.flatnonzero(np.frombuffer(text.encode("utf-8", "surrogatepass"), np.uint8) == 10) if text.isascii() \
        else np.array([i for i, c in enumerate(text) if c == "\n"], dtype=np.int64)
    lines = (np.searchsorted(newlines, np.asarray(starts, dtype=np.int64)) + 1).tolist()
    return [(kind, arrays[value] if kind == "arr" else value, line) for (kind, value), line in zip(out, lines)]


def _arrays(bodies, text, path):
    """The numbers of each numbers-only array body [(text, offset)], parsed together (one C pass:
    numpy's text reader, 1.7x numpy.fromstring's speed, the bodies on one line with a NaN between
    them), each a float64 array; a body that is not all numbers is an error naming its line."""
    if not bodies:
        return []
    raw = " nan ".join(b for b, _ in bodies).encode("ascii", "replace").translate(_BLANKS)
    flat = None
    if not raw.replace(b" nan ", b" ").translate(None, _NUMBER_BYTES):   # number characters and blanks only
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)   # numpy's note on an empty text
                flat = np.loadtxt(io.StringIO(raw.decode("ascii")), dtype=np.float64, ndmin=1, comments=None)
        except ValueError:   # a word of number characters that is not a number
            flat = None
    if flat is not None and np.isnan(flat).sum() != len(bodies) - 1:   # a "nan" of the file's own
        flat = None
    if flat is None:
        for b, at in bodies:   # the first body that is not all numbers (words split at ASCII blanks)
            bad = next((w for w in re.finditer(r"[^ \t\n\r\f\v]+", b) if not re.fullmatch(_NUMBER, w.group())), None)
            if bad is not None:
                raise RibError(f"{path}:{text.count(chr(10), 0, at + bad.start()) + 1}: {bad.group()!r} is not a number")
        raise RibError(f"{path}: an array's numbers do not read")
    cut = np.flatnonzero(np.isnan(flat)).tolist()
    return [flat[a + 1:b] for a, b in zip([-1] + cut, cut + [len(flat)])]


def requests(toks, path):
    """(name, args, line): args a list of numbers, strings and lists (arrays)."""
    k = 0
    while k < len(toks):
        kind, name, line = toks[k]
        if kind != "req":
            raise RibError(f"{path}:{line}: expected a request, got {'an array' if kind in ('[', 'arr') else repr(name)}")
        k += 1
        args = []
        while k < len(toks) and toks[k][0] != "req":
            kind, value, vline = toks[k]
            if kind == "]":
                raise RibError(f"{path}:{vline}: ']' without '['")
            if kind == "arr":
                args.append(value)
            elif kind == "[":
                arr, k = [], k + 1
                while k < len(toks) and toks[k][0] in ("num", "str"):
                    arr.append(toks[k][1])
                    k += 1
                if k >= len(toks) or toks[k][0] != "]":
                    raise RibError(f"{path}:{vline}: '[' without ']'")
                args.append(arr)
            else:
                args.append(value)
            k += 1
        yield name, args, line


def _params(args, where):
    """A parameter list (name, value, ...) -> {bare name: value list}; the inline type dropped."""
    if len(args) % 2:
        raise RibError(f"{where}: a parameter list needs name-value pairs, got {len(args)} items")
    out = {}
    for name, value in zip(args[::2], args[1::2]):
        if not isinstance(name, str):
            raise RibError(f"{where}: expected a parameter name, got {value!r}")
        out[name.split()[-1]] = value if isinstance(value, (list, np.ndarray)) else [value]
    return out


def _nums(value, where, count=None, what="numbers"):
    """value, checked to be count finite numbers: an array token (a float64 array) or a list."""
    arr = value if isinstance(value, np.ndarray) else np.asarray(value) if isinstance(value, list) else None
    if arr is None or (arr.dtype != np.float64 and len(value)):   # a string among them, or not a list
        raise RibError(f"{where}: expected {what}")
    if count is not None and len(value) != count:
        raise RibError(f"{where}: expected {count} {what}, got {len(value)}")
    if not np.isfinite(arr).all():
        raise RibError(f"{where}: {what} must be finite")
    return value


def _our_orientation(orientation, object_to_camera):
    """A Sides 1 primitive's `orientation` key: which side of ours is RenderMan's front. RenderMan's
    normal is dP/du x dP/dv in (left-handed) camera space, flipped where the orientation is
    right-handed ("outside" takes the object space's handedness: left where the object-to-camera
    transform keeps it, det > 0; "inside" the other), and the front faces the eye. In our space,
    z negated, that normal becomes minus ours, so RenderMan's front is our "reverse" for a
    left-handed orientation and our "normal" for a right-handed one."""
    det = np.linalg.det(object_to_camera[:3, :3])
    if orientation in ("outside", "inside"):
        orientation = ("lh" if det > 0 else "rh") if orientation == "outside" else ("rh" if det > 0 else "lh")
    return "reverse" if orientation == "lh" else "normal"


class _Reader:
    def __init__(self, path):
        self.path = path
        self.frames = []
        self.options = {"format": (640, 480, 1.0), "fov": 90.0, "near": None, "screen": None, "aspect": None,
                        "displays": [], "samples": None, "filter": None, "exposure": None}
        self.option_stack = []
        self.ctm = np.eye(4)
        self.attrs = {"color": (1.0, 1.0, 1.0), "surface": ("matte", {}), "basis": (BASES["bezier"], BASES["bezier"]),
                      "sides": 2, "orientation": "outside"}
        self.stack = []          # (kind, ctm, attrs) for AttributeBegin, TransformBegin, WorldBegin, FrameBegin
        self.world = None        # the world's content while in WorldBegin/End
        self.frame_number = None
        self.objects = {}        # ObjectBegin handle -> [(object, its transform relative to ObjectBegin's)]
        self.defining = None     # (handle, ctm at ObjectBegin, list) while in ObjectBegin/End
        self.pending_shadows = []   # MakeShadow requests since the last frame
        self._ours = None           # (CTM, its transform to our world): _to_ours

    def warn(self, where, message):
        warnings.warn(RibWarning(f"{where}: {message}"), stacklevel=3)

    # -- the stream ------------------------------------------------------------------------
    def read(self, path, depth=0):
        try:
            with open(path, encoding="utf-8", errors="strict") as f:
                text = f.read()
        except (OSError, UnicodeDecodeError) as e:
            reason = e.strerror if isinstance(e, OSError) and e.strerror else str(e)
            raise RibError(f"{path}: cannot read: {reason}") from None
        run = []   # consecutive plain Patch requests, taken together (_patch_run)
        for name, args, line in requests(tokens(text, path), path):
            if (name == "Patch" and len(args) == 3 and args[1] == "P" and isinstance(args[2], np.ndarray)
                    and len(args[2]) == (48 if args[0] == "bicubic" else 12 if args[0] == "bilinear" else -1)
                    and (not run or run[0][0] == args[0]) and self.world is not None):
                run.append((args[0], args[2], line))
                continue
            if run:
                self._patch_run(run, path)
                run = []
            where = f"{path}:{line}"
            handler = getattr(self, "r_" + name, None)
            if name in NO_ARGUMENTS and args:
                raise RibError(f"{where}: {name} takes no arguments, got {len(args)}")
            if handler is not None:
                try:
                    handler(args, where, path, depth)
                except (ValueError, TypeError, IndexError) as e:
                    if isinstance(e, SceneError):
                        raise
                    raise RibError(f"{where}: {name}: {e}") from None
            elif name in ("version", "Version"):
                pass   # the stream's version line
            elif name in SKIPPED:
                self.warn(where, f"{name} is outside patchcl's RIB subset: skipped")
            else:
                raise RibError(f"{where}: unknown request {name!r}")
        if run:
            self._patch_run(run, path)

    def _patch_run(self, run, path):
        """Consecutive `Patch "bicubic"|"bilinear" "P" [...]` requests (the same attributes and
        transform): as r_Patch each, but their points in one array and one object."""
        pts = np.stack([r[1] for r in run])
        where = f"{path}:{run[0][2]}"
        if not np.isfinite(pts).all():
            k = int(np.flatnonzero(~np.isfinite(pts).all(1))[0])
            raise RibError(f"{path}:{run[k][2]}: P: numbers must be finite")
        n = 4 if run[0][0] == "bicubic" else 2
        obj = {"patches": pts.reshape(len(run), n, n, 3).transpose(0, 2, 1, 3), "type": run[0][0]}
        if n == 4:
            obj["basis"] = self._basis_json()
        self._geometry(obj, where)

    def finish(self):
        if self.stack:
            kind, _, _, line = self.stack[-1]
            raise RibError(f"{self.path}: {kind}Begin at {line} has no {kind}End")
        if not self.frames:
            raise RibError(f"{self.path}: no WorldBegin/WorldEnd: nothing to render")
        return self.frames

    # -- options ---------------------------------------------------------------------------
    def r_Format(self, a, where, *_):
        w, h, par = _nums(a, where, 3, "numbers (width, height, pixel aspect ratio)")
        if w < 1 or h < 1 or w != int(w) or h != int(h):
            raise RibError(f"{where}: Format: width and height must be positive integers")
        if par != 1.0:
            self.warn(where, f"Format: pixel aspect ratio {par:g} is not supported: square pixels")
        self.options["format"] = (int(w), int(h), par)

    def r_Projection(self, a, where, *_):
        if not a or not isinstance(a[0], str):
            raise RibError(f"{where}: Projection: expected a projection name")
        if a[0] != "perspective":
            self.warn(where, f"Projection {a[0]!r} is outside the subset: perspective kept")
            return
        p = _params(a[1:], where)
        if "fov" in p:
            (fov,) = _nums(p["fov"], where + ": fov", 1)
            if not 0 < fov < 180:
                raise RibError(f"{where}: Projection: fov must be in (0, 180) degrees, got {fov:g}")
            self.options["fov"] = fov

    def r_Clipping(self, a, where, *_):
        near, far = _nums(a, where, 2, "numbers (near, far)")
        if not 0 < near < far:
            raise RibError(f"{where}: Clipping: expected 0 < near < far, got {near:g} {far:g}")
        self.options["near"] = near

    def r_ScreenWindow(self, a, where, *_):
        self.options["screen"] = (tuple(_nums(a, where, 4, "numbers (left, right, bottom, top)")), where)

    def r_FrameAspectRatio(self, a, where, *_):
        self.options["aspect"] = (_nums(a, where, 1)[0], where)

    def r_Display(self, a, where, *_):
        if len(a) < 3 or not all(isinstance(x, str) for x in a[:3]):
            raise RibError(f"{where}: Display: expected a name, a type and a mode")
        name, kind, mode = a[:3]
        if not name.startswith("+"):
            self.options["displays"] = []
        if kind == "framebuffer":
            self.warn(where, f"Display {name!r} \"framebuffer\": no display here, skipped")
            return
        if mode not in RIB_CHANNELS:
            self.warn(where, f"Display mode {mode!r} is outside the subset ({', '.join(RIB_CHANNELS)}): skipped")
            return
        self.options["displays"].append((name.lstrip("+"), kind, mode))

    def r_PixelSamples(self, a, where, *_):
        x, y = _nums(a, where, 2)
        n = max(1, math.ceil(max(x, y)))
        if x != y or n != x:
            self.warn(where, f"PixelSamples {x:g} {y:g}: patchcl takes n x n samples, {n} x {n}")
        self.options["samples"] = n

    def r_PixelFilter(self, a, where, *_):
        if len(a) != 3 or not isinstance(a[0], str):
            raise RibError(f"{where}: PixelFilter: expected a filter name and two widths")
        xw, yw = _nums(a[1:], where, 2)
        if a[0] not in FILTERS:
            self.warn(where, f"PixelFilter {a[0]!r} is outside the subset ({', '.join(FILTERS)}): the default kept")
            return
        if xw != yw:
            self.warn(where, f"PixelFilter widths {xw:g} {yw:g}: one width, {max(xw, yw):g}")
        self.options["filter"] = (FILTERS[a[0]], max(xw, yw))

    def r_Exposure(self, a, where, *_):
        gain, gamma = _nums(a, where, 2)
        if not (gain > 0 and gamma > 0):
            raise RibError(f"{where}: Exposure: gain and gamma must be > 0, got {gain:g} {gamma:g}")
        self.options["exposure"] = [gain, gamma]

    # -- blocks ------------------------------------------------------------------------------
    def _push(self, kind, where):
        self.stack.append((kind, self.ctm.copy(), dict(self.attrs), where.rsplit(":", 1)[-1]))

    def _pop(self, kind, where):
        if not self.stack or self.stack[-1][0] != kind:
            open_ = f"; {self.stack[-1][0]}Begin at line {self.stack[-1][3]} is open" if self.stack else ""
            raise RibError(f"{where}: {kind}End without {kind}Begin{open_}")
        _, self.ctm, self.attrs, _ = self.stack.pop()

    def r_FrameBegin(self, a, where, *_):
        (n,) = _nums(a, where, 1) if a else (len(self.frames) + 1.0,)
        self.frame_number = int(n)
        self.option_stack.append({k: (list(v) if isinstance(v, list) else v) for k, v in self.options.items()})
        self._push("Frame", where)

    def r_FrameEnd(self, a, where, *_):
        self._pop("Frame", where)
        self.options = self.option_stack.pop()
        self.frame_number = None

    def r_WorldBegin(self, a, where, *_):
        if self.world is not None:
            raise RibError(f"{where}: WorldBegin inside a world")
        self._push("World", where)
        self.world = {"camera": self.ctm.copy(), "lights": [], "objects": []}
        self.ctm = np.eye(4)

    def r_WorldEnd(self, a, where, *_):
        self._pop("World", where)
        self.frames.append(self.frame(where))
        self.world = None

    def r_AttributeBegin(self, a, where, *_):
        self._push("Attribute", where)

    def r_AttributeEnd(self, a, where, *_):
        self._pop("Attribute", where)

    def r_TransformBegin(self, a, where, *_):
        self._push("Transform", where)

    def r_TransformEnd(self, a, where, *_):
        attrs = self.attrs
        self._pop("Transform", where)
        self.attrs = attrs   # only the transform is restored

    def r_ObjectBegin(self, a, where, *_):
        if self.defining is not None:
            raise RibError(f"{where}: ObjectBegin inside ObjectBegin")
        if len(a) != 1:
            raise RibError(f"{where}: ObjectBegin: expected one handle")
        self._push("Object", where)
        self.defining = (a[0], self.ctm.copy(), [])

    def r_ObjectEnd(self, a, where, *_):
        if self.defining is None:
            raise RibError(f"{where}: ObjectEnd without ObjectBegin")
        handle, _, items = self.defining
        self._pop("Object", where)
        self.objects[handle] = items
        self.defining = None

    def r_ObjectInstance(self, a, where, *_):
        if len(a) != 1 or a[0] not in self.objects:
            raise RibError(f"{where}: ObjectInstance: unknown object {a[0] if a else None!r}")
        self._need_world(where, "ObjectInstance")
        for obj, rel in self.objects[a[0]]:
            self._emit(dict(obj), self.ctm @ rel)

    def r_ReadArchive(self, a, where, path, depth):
        if len(a) != 1 or not isinstance(a[0], str):
            raise RibError(f"{where}: ReadArchive: expected a file name")
        if depth >= MAX_ARCHIVE_DEPTH:
            raise RibError(f"{where}: ReadArchive: archives nested deeper than {MAX_ARCHIVE_DEPTH}")
        name = a[0]
        full = name if os.path.isabs(name) else os.path.join(os.path.dirname(path), name)
        if not os.path.isfile(full):
            raise RibError(f"{where}: ReadArchive: cannot read {full}: no such file")
        self.read(full, depth + 1)

    def r_MakeShadow(self, a, where, path, *_):
        if len(a) < 2 or not all(isinstance(x, str) for x in a[:2]):
            raise RibError(f"{where}: MakeShadow: expected a depth file and a shadow map name")
        self.pending_shadows.append((a[0], a[1], where))

    def r_Declare(self, a, where, *_):
        if len(a) != 2 or not all(isinstance(x, str) for x in a):
            raise RibError(f"{where}: Declare: expected a name and a declaration")

    # -- transforms ----------------------------------------------------------------------------
    def _concat(self, m):
        self.ctm = self.ctm @ m

    def r_Identity(self, a, where, *_):
        self.ctm = np.eye(4)   # in the world: world space; before it: camera space

    def r_Transform(self, a, where, *_):
        self.ctm = np.array(_nums(a[0] if len(a) == 1 else a, where, 16), dtype=np.float64).reshape(4, 4).T

    def r_ConcatTransform(self, a, where, *_):
        self._concat(np.array(_nums(a[0] if len(a) == 1 else a, where, 16), dtype=np.float64).reshape(4, 4).T)

    def r_Translate(self, a, where, *_):
        m = np.eye(4)
        m[:3, 3] = _nums(a, where, 3)
        self._concat(m)

    def r_Rotate(self, a, where, *_):
        angle, *axis = _nums(a, where, 4)
        unit = _unit(axis)
        if unit is None:
            raise ValueError("the rotation axis must be non-zero")
        m = np.eye(4)
        m[:3, :3] = _rotation(angle, unit)   # the scene's transform: the same matrix as a JSON "rotate"
        self._concat(m)

    def r_Scale(self, a, where, *_):
        self._concat(np.diag([*_nums(a, where, 3), 1.0]))

    def r_CoordinateSystem(self, a, where, *_):
        if len(a) != 1 or not isinstance(a[0], str):
            raise RibError(f"{where}: CoordinateSystem: expected a name")   # named spaces serve CoordSysTransform, skipped

    # -- attributes ----------------------------------------------------------------------------
    def r_Color(self, a, where, *_):
        self.attrs["color"] = tuple(_nums(a[0] if len(a) == 1 else a, where, 3))

    def r_Opacity(self, a, where, *_):
        if tuple(_nums(a[0] if len(a) == 1 else a, where, 3)) != (1.0, 1.0, 1.0):
            self.warn(where, "Opacity: patchcl renders opaque surfaces only: opaque")

    def r_Orientation(self, a, where, *_):
        if len(a) != 1 or a[0] not in REVERSED:
            raise RibError(f"{where}: Orientation: expected outside, inside, lh or rh")
        self.attrs["orientation"] = a[0]

    def r_ReverseOrientation(self, a, where, *_):
        self.attrs["orientation"] = REVERSED[self.attrs["orientation"]]

    def r_Sides(self, a, where, *_):
        (n,) = _nums(a, where, 1)
        if n not in (1.0, 2.0):
            raise RibError(f"{where}: Sides: expected 1 or 2, got {n:g}")
        self.attrs["sides"] = int(n)

    def r_Surface(self, a, where, *_):
        if not a or not isinstance(a[0], str):
            raise RibError(f"{where}: Surface: expected a shader name")
        p = _params(a[1:], where)
        if a[0] not in SURFACES:
            self.warn(where, f"Surface {a[0]!r} is outside the subset ({', '.join(SURFACES)}): matte")
            self.attrs["surface"] = ("matte", {})
            return
        self.attrs["surface"] = (a[0], p)

    def r_Basis(self, a, where, *_):
        if len(a) != 4:
            raise RibError(f"{where}: Basis: expected ubasis ustep vbasis vstep")
        out = []
        for b, step in ((a[0], a[1]), (a[2], a[3])):
            (step,) = _nums([step], where, 1)
            if isinstance(b, str):
                if b not in BASES:
                    raise RibError(f"{where}: Basis: unknown basis {b!r} (known: {', '.join(BASES)})")
                out.append((BASES[b][0], int(step)))
            else:
                out.append((np.array(_nums(b, where, 16), dtype=np.float64).reshape(4, 4), int(step)))
            if not 1 <= step <= 4 or step != int(step):
                raise RibError(f"{where}: Basis: a step must be 1 to 4, got {step:g}")
        self.attrs["basis"] = tuple(out)

    def r_LightSource(self, a, where, *_):
        self._need_world(where, "LightSource")
        if len(a) < 2 or not isinstance(a[0], str):
            raise RibError(f"{where}: LightSource: expected a shader name and a handle")
        name, p = a[0], _params(a[2:], where)
        intensity = _nums(p.get("intensity", [1.0]), where + ": intensity", 1)[0]
        color = list(_nums(p.get("lightcolor", [1.0, 1.0, 1.0]), where + ": lightcolor", 3))
        m = self._to_ours(self.ctm)
        if name == "ambientlight":
            self.world["lights"].append({"type": "ambient", "color": color, "intensity": intensity})
        elif name == "distantlight":
            src = np.array(_nums(p.get("from", [0.0, 0.0, 0.0]), where + ": from", 3))
            dst = np.array(_nums(p.get("to", [0.0, 0.0, 1.0]), where + ": to", 3))
            self.world["lights"].append({"type": "distant", "color": color, "intensity": intensity,
                                         "to_light": (m[:3, :3] @ (src - dst)).tolist()})
        elif name == "pointlight":
            src = np.array(_nums(p.get("from", [0.0, 0.0, 0.0]), where + ": from", 3))
            self.world["lights"].append({"type": "point", "color": color, "intensity": intensity,
                                         "position": (m[:3, :3] @ src + m[:3, 3]).tolist()})
        elif name in ("spotlight", "shadowspot"):
            src = np.array(_nums(p.get("from", [0.0, 0.0, 0.0]), where + ": from", 3))
            dst = np.array(_nums(p.get("to", [0.0, 0.0, 1.0]), where + ": to", 3))
            cone = math.degrees(_nums(p.get("coneangle", [math.radians(30.0)]), where + ": coneangle", 1)[0])
            delta = math.degrees(_nums(p.get("conedeltaangle", [math.radians(5.0)]), where + ": conedeltaangle", 1)[0])
            beam = _nums(p.get("beamdistribution", [2.0]), where + ": beamdistribution", 1)[0]
            light = {"type": "spot", "color": color, "intensity": intensity,
                     "position": (m[:3, :3] @ src + m[:3, 3]).tolist(), "look_at": (m[:3, :3] @ dst + m[:3, 3]).tolist(),
                     "cone_angle": cone, "cone_delta": min(delta, cone), "beam_distribution": beam}
            if name == "shadowspot":
                names = p.get("shadowname", [""])
                if not names or not isinstance(names[0], str) or not names[0]:
                    raise RibError(f"{where}: LightSource \"shadowspot\": expected a \"shadowname\"")
                samples = _nums(p.get("samples", [16.0]), where + ": samples", 1)[0]
                light["shadow"] = {"map": os.path.abspath(names[0]), "samples": max(1, min(16, round(math.sqrt(samples)))),
                                   "blur": _nums(p.get("blur", [0.0]), where + ": blur", 1)[0],
                                   "bias": _nums(p.get("bias", [0.0]), where + ": bias", 1)[0],
                                   "map_from_scene": np.linalg.inv(FLIP @ self.world["camera"]).tolist()}
            self.world["lights"].append(light)
        else:
            self.warn(where, f"LightSource {name!r} is outside the subset (ambientlight, distantlight, pointlight, "
                             f"spotlight, shadowspot): skipped")

    # -- geometry ------------------------------------------------------------------------------
    def _need_world(self, where, what):
        if self.world is None:
            raise RibError(f"{where}: {what} outside WorldBegin/WorldEnd")

    def _material(self, where):
        """The current attributes as a JSON material (docs/scene-format.md, "RIB input"): one dict
        while they stay as they are (the cache goes with the attributes)."""
        key = (self.attrs["surface"], self.attrs["color"])
        cached = self.attrs.get("_material")
        if cached is not None and cached[0][0] is key[0] and cached[0][1] == key[1]:   # the same Surface request
            return cached[1]
        shader, p = self.attrs["surface"]
        color = list(self.attrs["color"])
        def num(key, default):
            return _nums(p.get(key, [default]), f"{where}: {key}", 1)[0]
        m = {"color": color, "ka": num("Ka", 1.0), "kd": 0.0, "ks": 0.0}
        if shader == "constant":
            m.update(ka=1.0, constant=True)
        elif shader == "matte":
            m.update(kd=num("Kd", 1.0))
        elif shader in ("plastic", "paintedplastic"):
            m.update(kd=num("Kd", 0.5), ks=num("Ks", 0.5), exponent=1.0 / max(num("roughness", 0.1), 1e-6),
                     specular_color=list(_nums(p.get("specularcolor", [1.0, 1.0, 1.0]), where, 3)))
            if shader == "paintedplastic" and p.get("texturename", [""])[0]:
                m["texture"] = p["texturename"][0]
        elif shader == "metal":
            m.update(ks=num("Ks", 1.0), exponent=1.0 / max(num("roughness", 0.1), 1e-6), specular_color=color)
        self.attrs["_material"] = (key, m)
        return m

    def _to_ours(self, ctm):
        """Object (CTM) to our world: RenderMan's camera space, z negated (the last one kept: a
        transform request makes a new CTM array, so the same array is the same transform)."""
        if self._ours is None or self._ours[0] is not ctm:
            self._ours = (ctm, FLIP @ self.world["camera"] @ ctm)
        return self._ours[1]

    def _emit(self, obj, ctm):
        sides, orientation = obj.pop("_sides"), obj.pop("_orientation")
        obj["transform"] = {"matrix": self._to_ours(ctm)}
        if sides == 1:
            obj["sides"], obj["orientation"] = 1, _our_orientation(orientation, self.world["camera"] @ ctm)
        objects = self.world["objects"]
        last = objects[-1] if objects else None
        if (last is not None and "patches" in obj and "patches" in last and "st" not in obj and "st" not in last
                and "weights" not in obj and "weights" not in last
                and last["transform"]["matrix"] is obj["transform"]["matrix"] and last["material"] is obj["material"]
                and last.get("basis") is obj.get("basis") and last["type"] == obj["type"]
                and last.get("sides") == obj.get("sides") and last.get("orientation") == obj.get("orientation")):
            last["_parts"].append(obj["patches"])   # one object: the same attributes and transform
            return
        if "patches" in obj:
            obj["_parts"] = [obj["patches"]]
        objects.append(obj)

    def _geometry(self, obj, where):
        self._need_world(where, "geometry")
        obj["material"] = self._material(where)
        obj["name"] = where
        obj["_sides"], obj["_orientation"] = self.attrs["sides"], self.attrs["orientation"]
        if self.defining is not None:
            self.defining[2].append((obj, np.linalg.inv(self.defining[1]) @ self.ctm))
        else:
            self._emit(obj, self.ctm)

    def _points(self, p, where, count):
        """(points (count, 3), weights (count,) or None): "P", or "Pw" (homogeneous x y z w: the
        point (x, y, z) / w, rational)."""
        if "Pw" in p:
            pw = np.asarray(_nums(p["Pw"], where + ": Pw", 4 * count), dtype=np.float64).reshape(count, 4)
            if not (pw[:, 3] > 0).all():
                raise RibError(f"{where}: Pw: every weight (the fourth coordinate) must be > 0")
            return pw[:, :3] / pw[:, 3:], pw[:, 3]
        if "P" in p:
            return np.asarray(_nums(p["P"], where + ": P", 3 * count), dtype=np.float64).reshape(count, 3), None
        raise RibError(f"{where}: expected \"P\", \"Pw\" or \"Pz\" with {count} points")

    def _basis_json(self):
        """The current basis as the JSON `basis` (one list while it stays, cached with the attributes)."""
        cached = self.attrs.get("_basis")
        if cached is None or cached[0] is not self.attrs["basis"]:
            (mu, su), (mv, sv) = self.attrs["basis"]
            cached = self.attrs["_basis"] = (self.attrs["basis"],
                                              [{"matrix": mu.tolist(), "step": su}, {"matrix": mv.tolist(), "step": sv}])
        return cached[1]

    def _st(self, p, where, count):
        if "st" not in p:
            return None
        st = _nums(p["st"], where + ": st", 2 * count)
        return np.array(st, dtype=np.float64).reshape(count, 2)

    def r_Patch(self, a, where, *_):
        if not a or a[0] not in ("bicubic", "bilinear"):
            raise RibError(f"{where}: Patch: expected \"bicubic\" or \"bilinear\"")
        n = 4 if a[0] == "bicubic" else 2
        p = _params(a[1:], where)
        if "Pz" in p and "P" not in p:
            z = _nums(p["Pz"], where + ": Pz", n * n)
            g = np.linspace(0.0, 1.0, n)
            pts, w = np.array([[g[k % n], g[k // n], z[k]] for k in range(n * n)]), None
        else:
            pts, w = self._points(p, where, n * n)
        G = pts.reshape(n, n, 3).transpose(1, 0, 2)    # u fastest in RIB: P[j * n + i] -> G[i][j]
        obj = {"patches": G[None], "type": a[0]}
        if w is not None:
            obj["weights"] = w.reshape(n, n).T[None]
        if n == 4:
            obj["basis"] = self._basis_json()
        st = self._st(p, where, 4)
        if st is not None:
            obj["st"] = st.tolist()
        self._geometry(obj, where)

    def r_PatchMesh(self, a, where, *_):
        if len(a) < 5 or a[0] not in ("bicubic", "bilinear") or a[2] not in ("periodic", "nonperiodic") \
                or a[4] not in ("periodic", "nonperiodic"):
            raise RibError(f"{where}: PatchMesh: expected type nu uwrap nv vwrap and parameters")
        nu, nv = (int(x) for x in _nums([a[1], a[3]], where, 2))
        if nu < 1 or nv < 1:
            raise RibError(f"{where}: PatchMesh: nu and nv must be positive")
        p = _params(a[5:], where)
        pts, w = self._points(p, where, nu * nv)
        mesh = pts.reshape(nv, nu, 3).transpose(1, 0, 2)  # mesh[i][j], i along u
        obj = {"mesh": mesh, "type": a[0], "periodic": [a[2] == "periodic", a[4] == "periodic"]}
        if w is not None:
            obj["weights"] = w.reshape(nv, nu).T
        if a[0] == "bicubic":
            obj["basis"] = self._basis_json()
        if "st" in p:   # varying: one (s, t) at each corner of the patch grid, u fastest
            try:
                (_, su), (_, sv) = self.attrs["basis"] if a[0] == "bicubic" else ((None, 1), (None, 1))
                nup = patch_count(nu, su, a[2] == "periodic", a[0] == "bilinear")
                nvp = patch_count(nv, sv, a[4] == "periodic", a[0] == "bilinear")
            except BasisError as e:
                raise RibError(f"{where}: {nu} x {nv} points: {e}") from None
            cu, cv = nup + (a[2] != "periodic"), nvp + (a[4] != "periodic")
            st = np.array(_nums(p["st"], where + ": st", 2 * cu * cv), dtype=np.float64).reshape(cv, cu, 2)
            A, B = np.meshgrid(np.arange(nup), np.arange(nvp))
            A, B = A.ravel(), B.ravel()
            corners = [st[B % cv, A % cu], st[B % cv, (A + 1) % cu], st[(B + 1) % cv, A % cu], st[(B + 1) % cv, (A + 1) % cu]]
            obj["st"] = np.stack(corners, 1).tolist()
        self._geometry(obj, where)

    # -- a frame -------------------------------------------------------------------------------
    def frame(self, where):
        o, w = self.options, self.world
        width, height, _ = o["format"]
        fov = o["fov"]
        if width < height:   # RenderMan's fov spans the shorter side
            fov = 2.0 * math.degrees(math.atan(math.tan(math.radians(fov) / 2.0) * height / width))
        a = width / height
        if o["screen"] is not None:
            (l, r, b, t), swhere = o["screen"]
            default = (-a, a, -1.0, 1.0) if a >= 1 else (-1.0, 1.0, -1.0 / a, 1.0 / a)
            k = t / default[3] if default[3] else 0
            if not (k > 0 and np.allclose([l, r, b, t], np.multiply(default, k), rtol=1e-9, atol=0)):
                self.warn(swhere, "ScreenWindow off-centre or of another aspect is not supported: the default")
            else:
                fov = 2.0 * math.degrees(math.atan(math.tan(math.radians(fov) / 2.0) * k))
        if o["aspect"] is not None and not math.isclose(o["aspect"][0], a, rel_tol=1e-6):
            self.warn(o["aspect"][1], "FrameAspectRatio other than the Format's is not supported: the Format's")
        materials, objects = {}, []
        constants = []
        for obj in w["objects"]:
            parts = obj.pop("_parts", None)
            if parts is not None:
                obj["patches"] = np.concatenate(parts) if len(parts) > 1 else parts[0]
            m = dict(obj["material"])
            constant = m.pop("constant", False)
            key = repr(sorted(m.items()))
            name = materials.setdefault(key, (f"m{len(materials)}", m))[0]
            if constant:
                constants.append(name)
            objects.append(dict(obj, material=name))
        mats = {name: m for name, m in materials.values()}
        lights = list(w["lights"])
        if constants:   # Ci = Cs: the ambient term alone at 1 (an ambient light of 1 where none)
            ambient = sum(l["intensity"] * max(l["color"]) for l in lights if l["type"] == "ambient")
            if ambient <= 0:
                lights.append({"type": "ambient", "color": [1.0, 1.0, 1.0], "intensity": 1.0})
                for name, m in mats.items():
                    m["ka"] = 0.0
                ambient = 1.0
            for name in constants:
                mats[name].update(ka=1.0 / ambient)
        image = {"width": width, "height": height}
        if o["samples"]:
            image["samples"] = o["samples"]
        if o["filter"]:
            image["filter"], image["filter_width"] = o["filter"]
        if o["exposure"]:
            image["exposure"] = o["exposure"]
        camera = {"eye": [0.0, 0.0, 0.0], "look_at": [0.0, 0.0, -1.0], "up": [0.0, 1.0, 0.0], "fov_y": fov}
        if o["near"] is not None:
            camera["near"] = o["near"]
        doc = {"image": image, "camera": camera, "lights": lights, "materials": mats, "objects": objects,
               "_names": [obj["name"] for obj in objects]}
        number = self.frame_number if self.frame_number is not None else len(self.frames) + 1
        frame = RibFrame(number=number, doc=doc, path=self.path, displays=list(o["displays"]),
                         ours_from_rib=FLIP @ w["camera"], make_shadows=self.pending_shadows)
        self.pending_shadows = []
        maps = [l for l in lights if "map" in l.get("shadow", {})]
        if maps:   # validated now without the maps, which an earlier frame may only write when it renders
            check = dict(doc, lights=[dict(l, shadow={k: v for k, v in l["shadow"].items() if k != "map"})
                                      if "shadow" in l else l for l in lights])
            _build(check, self.path, doc["_names"])
        else:
            frame._scene = _build(doc, self.path, doc["_names"])
        return frame


def read_rib(path):
    """The frames of an ASCII RIB file, each a validated Scene with its displays."""
    label = os.fsdecode(path)
    r = _Reader(label)
    r.read(label)
    return r.finish()
