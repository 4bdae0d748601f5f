"""Map files people have: Moving AI `.map` and `.scen`, ROS map_server YAML + PGM, `.npy` and `.png`.

Every reader returns a `LoadedMap` (a ``uint8`` grid and the notes a user should see); a bad file raises one
`MapError` line naming the file and the problem. Formats, notes and limits: docs/maps.md, "The readers".
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.errors import MapError

__all__ = [
    "BENCHMARK_DIR",
    "BENCHMARK_KINDS",
    "MAP_SUFFIXES",
    "LoadedMap",
    "RosMapMeta",
    "ScenTask",
    "benchmark_kind",
    "benchmark_maps",
    "crop_grid",
    "downsample_grid",
    "find_scen",
    "free_areas",
    "parse_movingai_map",
    "parse_pgm",
    "parse_scen",
    "read_map",
    "read_scen",
    "scen_map_path",
]

#: Extensions `read_map` understands.
MAP_SUFFIXES = (".map", ".yaml", ".yml", ".pgm", ".npy", ".png")
#: Moving AI symbols: passable and blocked (S swamp and W water are blocked for a ground robot).
PASSABLE = frozenset(".G")
BLOCKED = frozenset("@OTSW")
#: No real map file is bigger than this many cells; a header that claims more is corrupt (or a memory bomb).
MAX_FILE_CELLS = 1 << 28
#: A ROS map in which more than this share of the known cells is occupied, and at least INVERTED_EDGE_SHARE of
#: the free cells touch an occupied one, is an inverted image (`looks_inverted`).
INVERTED_OCCUPIED_SHARE = 0.75
INVERTED_EDGE_SHARE = 0.9

#: The public benchmark maps committed with bjot (benchmarks/maps/movingai/README.md says where from).
BENCHMARK_DIR = Path(__file__).resolve().parent.parent / "benchmarks" / "maps" / "movingai"
#: Map kinds of benchmark names, in the order `benchmark_kind` tries them.
BENCHMARK_KINDS = ("maze", "room", "warehouse", "random", "empty", "city", "game")


@dataclass(frozen=True)
class RosMapMeta:
    """The map_server fields of a ROS map (metadata: bjot plans on cells, one move per cell)."""

    image: str
    resolution: float
    origin: tuple[float, float, float]
    negate: bool
    occupied_thresh: float
    free_thresh: float
    mode: str


@dataclass
class LoadedMap:
    """A map read from a file: the grid, what was read and the notes a user should see."""

    grid: np.ndarray
    source: str
    fmt: str
    notes: list[str] = field(default_factory=list)
    unknown_cells: int = 0
    ros: RosMapMeta | None = None


@dataclass(frozen=True)
class ScenTask:
    """One line of a Moving AI `.scen` file: start and goal as (x, y), the benchmark's optimal length."""

    bucket: int
    map_name: str
    width: int
    height: int
    start: tuple[int, int]
    goal: tuple[int, int]
    optimal: float


# --------------------------------------------------------------------------- Moving AI .map


def parse_movingai_map(text: str, source: str = "map") -> np.ndarray:
    """A Moving AI `.map` text as a grid; raises MapError naming `source` and the first problem."""
    lines = text.splitlines()
    header: dict[str, int] = {}
    i = 0
    if not lines or not lines[0].strip():
        raise MapError(f"{source}: empty file, expected a Moving AI map starting 'type octile'")
    first = lines[0].split()
    if first[0].lower() != "type" or len(first) != 2:
        raise MapError(f"{source}: line 1 is {lines[0][:40]!r}, expected 'type octile' (a Moving AI .map)")
    if first[1].lower() != "octile":
        raise MapError(f"{source}: map type {first[1]!r} is not supported (only 'type octile')")
    i = 1
    while True:
        if i >= len(lines):
            missing = [k for k in ("height", "width") if k not in header] + ["map"]
            raise MapError(f"{source}: truncated header: the file ends before {' and '.join(repr(m) for m in missing)}")
        words = lines[i].split()
        i += 1
        if not words:
            continue
        key = words[0].lower()
        if key == "map" and len(words) == 1:
            break
        if key in ("height", "width") and len(words) == 2:
            if key in header:
                raise MapError(f"{source}: line {i}: {key} given twice")
            try:
                value = int(words[1])
            except ValueError:
                raise MapError(f"{source}: line {i}: {key} {words[1]!r} is not a whole number") from None
            if value < 1:
                raise MapError(f"{source}: line {i}: {key} {value} must be at least 1")
            header[key] = value
            continue
        raise MapError(f"{source}: line {i}: {lines[i - 1][:40]!r} in the header, expected 'height H', 'width W' "
                       f"or 'map'")
    for key in ("height", "width"):
        if key not in header:
            raise MapError(f"{source}: the header has no {key!r} line before 'map'")
    h, w = header["height"], header["width"]
    if h * w > MAX_FILE_CELLS:
        raise MapError(f"{source}: header claims {w}x{h} cells, more than any map file bjot reads ({MAX_FILE_CELLS})")
    rows = [ln.rstrip() for ln in lines[i:]]
    while rows and not rows[-1]:
        rows.pop()  # blank lines at the end of the file
    if len(rows) != h:
        raise MapError(f"{source}: height says {h} rows but the file has {len(rows)}")
    grid = np.empty((h, w), dtype=np.uint8)
    for r, row in enumerate(rows):
        if len(row) != w:
            raise MapError(f"{source}: row {r} (line {i + r + 1}) has {len(row)} cells, width says {w}")
        chars = np.frombuffer(row.encode("latin-1", errors="replace"), dtype=np.uint8)
        passable = (chars == ord(".")) | (chars == ord("G"))
        blocked = np.isin(chars, np.frombuffer("".join(sorted(BLOCKED)).encode(), dtype=np.uint8))
        bad = ~(passable | blocked)
        if bad.any():
            col = int(np.argmax(bad))
            raise MapError(f"{source}: row {r} (line {i + r + 1}), column {col}: unknown symbol {row[col]!r} "
                           f"(passable: . G; blocked: @ O T S W)")
        grid[r] = blocked
    return grid


def _read_text(p: Path) -> str:
    try:
        data = p.read_bytes()
    except OSError as e:
        raise MapError(f"map file {str(p)!r} cannot be read: {e.strerror or e}") from None
    if b"\x00" in data[:4096]:
        raise MapError(f"map file {str(p)!r} is binary, not a text Moving AI map")
    return data.decode("latin-1")


# --------------------------------------------------------------------------- Moving AI .scen


def parse_scen(text: str, source: str = "scen") -> list[ScenTask]:
    """The tasks of a Moving AI `.scen` text (version 1); raises MapError on a malformed line."""
    lines = text.splitlines()
    if not lines or not lines[0].strip():
        raise MapError(f"{source}: empty file, expected a Moving AI scenario starting 'version 1'")
    head = lines[0].split()
    if len(head) != 2 or head[0].lower() != "version":
        raise MapError(f"{source}: line 1 is {lines[0][:40]!r}, expected 'version 1' (a Moving AI .scen)")
    try:
        version = float(head[1])
    except ValueError:
        raise MapError(f"{source}: version {head[1]!r} is not a number") from None
    if version < 1:
        raise MapError(f"{source}: scenario version {head[1]} has no optimal lengths (version 1 needed)")
    tasks = []
    for n, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        fields = line.split("\t") if "\t" in line else line.split()
        fields = [f.strip() for f in fields if f.strip()]
        if len(fields) != 9:
            raise MapError(f"{source}: line {n} has {len(fields)} fields, expected 9 "
                           "(bucket map width height start_x start_y goal_x goal_y optimal_length)")
        try:
            bucket, w, h, sx, sy, gx, gy = (int(fields[k]) for k in (0, 2, 3, 4, 5, 6, 7))
            optimal = float(fields[8])
        except ValueError:
            raise MapError(f"{source}: line {n}: a field is not a number: {line.strip()[:80]!r}") from None
        if not math.isfinite(optimal) or optimal < 0:
            raise MapError(f"{source}: line {n}: optimal length {fields[8]} is not a length")
        for name, v, hi in (("start x", sx, w), ("start y", sy, h), ("goal x", gx, w), ("goal y", gy, h)):
            if not 0 <= v < hi:
                raise MapError(f"{source}: line {n}: {name} {v} outside the {w}x{h} map")
        tasks.append(ScenTask(bucket, fields[1], w, h, (sx, sy), (gx, gy), optimal))
    if not tasks:
        raise MapError(f"{source}: no tasks after the version line")
    return tasks


def read_scen(path: str | Path, grid: np.ndarray | None = None) -> list[ScenTask]:
    """Read a `.scen` file; with `grid`, also check its size matches and every start and goal is free."""
    p = Path(path)
    if not p.exists():
        raise MapError(f"scenario file {str(p)!r} does not exist")
    tasks = parse_scen(_read_text(p), source=str(p))
    if grid is not None:
        h, w = grid.shape
        for n, t in enumerate(tasks):
            if (t.width, t.height) != (w, h):
                raise MapError(f"{p}: task {n} is for a {t.width}x{t.height} map, the map is {w}x{h}")
            for name, (x, y) in (("start", t.start), ("goal", t.goal)):
                if grid[y, x]:
                    raise MapError(f"{p}: task {n}: {name} ({x}, {y}) is an obstacle on the map: wrong map?")
    return tasks


def scen_map_path(scen: str | Path, tasks: list[ScenTask]) -> Path:
    """The map a `.scen` names, looked up beside the scenario file (its own path, then its file name)."""
    p = Path(scen)
    names = {t.map_name for t in tasks}
    if len(names) != 1:
        raise MapError(f"{p}: tasks name {len(names)} maps ({', '.join(sorted(names)[:3])}...), expected one")
    name = names.pop()
    for candidate in (p.parent / name, p.parent / Path(name).name):
        if candidate.exists():
            return candidate
    raise MapError(f"{p}: the map it names, {name!r}, is not beside it in {str(p.parent)!r}")


def find_scen(map_path: str | Path) -> Path | None:
    """A `.scen` beside a `.map`: NAME.scen, NAME.map.scen or the first NAME-*.scen (benchmark naming)."""
    p = Path(map_path)
    for candidate in (p.with_suffix(".scen"), p.with_name(p.name + ".scen")):
        if candidate.exists():
            return candidate
    found = sorted(p.parent.glob(f"{p.stem}-*.scen"))
    # 'maze-32-32-2-*.scen' must not pick up 'maze-32-32-2X...': the part after the stem is a scenario tag.
    found = [f for f in found if re.fullmatch(rf"{re.escape(p.stem)}-(random|even)-\d+\.scen", f.name)]
    return found[0] if found else None


# --------------------------------------------------------------------------- ROS map_server


def parse_pgm(data: bytes, source: str = "pgm") -> tuple[np.ndarray, int]:
    """A PGM (P5 binary or P2 text) as (pixels as int array, maxval); raises MapError naming the problem."""
    magic = data[:2]
    if magic not in (b"P5", b"P2"):
        raise MapError(f"{source}: not a PGM image (starts {data[:2]!r}, expected P5 or P2)")
    # Header: magic, width, height, maxval, separated by whitespace, '#' comments to the end of a line.
    tokens: list[int] = []
    pos = 2
    n = len(data)
    while len(tokens) < 3:
        while pos < n and data[pos : pos + 1].isspace():
            pos += 1
        if pos < n and data[pos : pos + 1] == b"#":
            while pos < n and data[pos : pos + 1] not in (b"\n", b"\r"):
                pos += 1
            continue
        start = pos
        while pos < n and not data[pos : pos + 1].isspace() and data[pos : pos + 1] != b"#":
            pos += 1
        if start == pos:
            raise MapError(f"{source}: truncated PGM header (width, height and maxval needed)")
        try:
            tokens.append(int(data[start:pos]))
        except ValueError:
            raise MapError(f"{source}: PGM header field {data[start:pos][:20]!r} is not a number") from None
    w, h, maxval = tokens
    if w < 1 or h < 1 or w * h > MAX_FILE_CELLS:
        raise MapError(f"{source}: PGM size {w}x{h} is not a map size")
    if not 1 <= maxval <= 65535:
        raise MapError(f"{source}: PGM maxval {maxval} outside 1..65535")
    if magic == b"P5":
        pos += 1  # exactly one whitespace byte ends the header
        depth = 1 if maxval < 256 else 2
        need = w * h * depth
        body = data[pos : pos + need]
        if len(body) < need:
            raise MapError(f"{source}: truncated PGM: {len(body)} bytes of pixels, {w}x{h} needs {need}")
        pixels = np.frombuffer(body, dtype=np.uint8 if depth == 1 else ">u2").astype(np.int64).reshape(h, w)
    else:
        text = re.sub(rb"#[^\n\r]*", b" ", data[pos:])
        try:
            values = np.array(text.split(), dtype=np.int64)
        except ValueError:
            raise MapError(f"{source}: a P2 pixel is not a number") from None
        if len(values) < w * h:
            raise MapError(f"{source}: truncated PGM: {len(values)} pixels, {w}x{h} needs {w * h}")
        pixels = values[: w * h].reshape(h, w)
    if pixels.max(initial=0) > maxval:
        raise MapError(f"{source}: a pixel value {int(pixels.max())} exceeds the PGM maxval {maxval}")
    return pixels, maxval


def _ros_meta(data: object, source: str) -> RosMapMeta:
    if not isinstance(data, dict):
        raise MapError(f"{source}: not a ROS map YAML (expected keys image, resolution, origin, ...)")
    allowed = {"image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh", "mode"}
    unknown = sorted(set(map(str, data)) - allowed)
    if unknown:
        raise MapError(f"{source}: unknown key {unknown[0]!r} (a ROS map YAML has {', '.join(sorted(allowed))})")
    for key in ("image", "resolution", "origin"):
        if key not in data:
            raise MapError(f"{source}: the ROS map YAML has no {key!r}")

    def number(key: str, default: float | None = None) -> float:
        value = data.get(key, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise MapError(f"{source}: {key} {value!r} is not a number")
        return float(value)

    image = data["image"]
    if not isinstance(image, str) or not image.strip():
        raise MapError(f"{source}: image {image!r} is not a file name")
    resolution = number("resolution")
    if resolution <= 0:
        raise MapError(f"{source}: resolution {resolution} must be > 0 (metres per cell)")
    origin = data["origin"]
    if (not isinstance(origin, list) or len(origin) != 3
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in origin)):
        raise MapError(f"{source}: origin {origin!r} must be [x, y, yaw]")
    negate = data.get("negate", 0)
    if negate not in (0, 1) or not isinstance(negate, (int, bool)):
        raise MapError(f"{source}: negate {negate!r} must be 0 or 1 (1: dark pixels are free)")
    occupied, free = number("occupied_thresh", 0.65), number("free_thresh", 0.196)
    if not 0.0 < occupied <= 1.0:
        raise MapError(f"{source}: occupied_thresh {occupied} outside (0, 1]")
    if not 0.0 <= free < occupied:
        raise MapError(f"{source}: free_thresh {free} must be in [0, occupied_thresh {occupied})")
    mode = str(data.get("mode", "trinary"))
    if mode not in ("trinary", "scale", "raw"):
        raise MapError(f"{source}: mode {mode!r} is not trinary, scale or raw")
    return RosMapMeta(image=image, resolution=resolution, origin=tuple(float(v) for v in origin),  # type: ignore[arg-type]
                      negate=bool(negate), occupied_thresh=occupied, free_thresh=free, mode=mode)


def _read_image_pixels(p: Path) -> tuple[np.ndarray, int]:
    """Grey pixels of a ROS map image and its maximum value: PGM by our parser, anything else through PIL."""
    try:
        data = p.read_bytes()
    except OSError as e:
        raise MapError(f"map image {str(p)!r} cannot be read: {e.strerror or e}") from None
    if data[:2] in (b"P5", b"P2"):
        return parse_pgm(data, source=str(p))
    try:
        from PIL import Image

        with Image.open(p) as img:
            return np.asarray(_flatten_alpha(img)).astype(np.int64), 255
    except Exception as e:  # PIL raises many types on corrupt files
        raise MapError(f"map image {str(p)!r} is corrupt or unreadable: {e}") from None


def occupancy(pixels: np.ndarray, maxval: int, meta: RosMapMeta) -> tuple[np.ndarray, np.ndarray]:
    """(obstacle mask, unknown mask) of map_server pixels: occupancy above occupied_thresh is an obstacle,
    below free_thresh free, in between unknown (bjot counts those as obstacles too)."""
    if meta.mode == "raw":
        # raw: the pixel is the occupancy in percent (0 free, 100 occupied); anything above 100 is unknown.
        p = pixels.astype(np.float64) / 100.0
        unknown_raw = pixels > 100
    else:
        p = pixels.astype(np.float64) / maxval if meta.negate else (maxval - pixels.astype(np.float64)) / maxval
        unknown_raw = np.zeros(pixels.shape, dtype=bool)
    occupied = (p > meta.occupied_thresh) & ~unknown_raw
    free = (p < meta.free_thresh) & ~unknown_raw
    unknown = ~occupied & ~free
    return occupied, unknown


def looks_inverted(occupied: np.ndarray, known: np.ndarray) -> bool:
    """An occupancy image read the wrong way round: walls come out as the free cells, so most known cells are
    occupied and nearly every free cell touches an occupied one (a wall is a line one or two pixels thick),
    where real free space is open area. A dense game level (83 % blocked, open rooms) is not flagged."""
    n_known = int(known.sum())
    free = known & ~occupied
    n_free = int(free.sum())
    if n_known < 16 or not n_free or occupied.sum() <= INVERTED_OCCUPIED_SHARE * n_known:
        return False
    padded = np.pad(occupied, 1)
    touches = padded[:-2, 1:-1] | padded[2:, 1:-1] | padded[1:-1, :-2] | padded[1:-1, 2:]
    return bool((touches & free).sum() >= INVERTED_EDGE_SHARE * n_free)


def read_ros_map(path: Path) -> LoadedMap:
    """A ROS map_server map from its YAML; unknown cells become obstacles and the notes say how many."""
    import yaml

    try:
        data = yaml.safe_load(path.read_text())
    except OSError as e:
        raise MapError(f"map file {str(path)!r} cannot be read: {e.strerror or e}") from None
    except (yaml.YAMLError, UnicodeDecodeError) as e:
        raise MapError(f"map file {str(path)!r} is not valid YAML: {str(e).splitlines()[0]}") from None
    meta = _ros_meta(data, str(path))
    image = Path(meta.image) if Path(meta.image).is_absolute() else path.parent / meta.image
    if not image.exists():
        raise MapError(f"{path}: image {meta.image!r} does not exist (looked for {str(image)!r})")
    pixels, maxval = _read_image_pixels(image)
    return _ros_loaded(pixels, maxval, meta, str(path), f"ROS map_server (image {image.name})")


def _ros_loaded(pixels: np.ndarray, maxval: int, meta: RosMapMeta, source: str, fmt: str) -> LoadedMap:
    occupied, unknown = occupancy(pixels, maxval, meta)
    known = ~unknown
    n_unknown = int(unknown.sum())
    if known.any() and not (~occupied & known).any():
        raise MapError(f"{source}: the map has no free cell: every known pixel is occupied (negate is "
                       f"{int(meta.negate)}; is the image inverted, free space dark? then set negate: "
                       f"{0 if meta.negate else 1})")
    if looks_inverted(occupied, known):
        share = occupied.sum() / known.sum()
        raise MapError(f"{source}: {share:.1%} of the known pixels are occupied and nearly every free one lies on "
                       f"an obstacle's edge: the image looks inverted (free space dark, walls light) for negate "
                       f"{int(meta.negate)}; fix the image or set negate: {0 if meta.negate else 1}")
    notes = []
    if n_unknown:
        notes.append(f"{n_unknown} unknown cells (occupancy between free_thresh {meta.free_thresh} and "
                     f"occupied_thresh {meta.occupied_thresh}) count as obstacles")
    if meta.mode == "scale":
        notes.append("mode scale: read as trinary (a cell is free, an obstacle or unknown)")
    grid = (occupied | unknown).astype(np.uint8)
    return LoadedMap(grid=grid, source=source, fmt=fmt, notes=notes, unknown_cells=n_unknown, ros=meta)


# --------------------------------------------------------------------------- PNG and .npy


def _flatten_alpha(img: object) -> object:
    """Greyscale of a PIL image with transparency composited onto white: a transparent pixel is free."""
    from PIL import Image

    assert isinstance(img, Image.Image)
    if img.mode in ("RGBA", "LA", "PA") or (img.mode == "P" and "transparency" in img.info):
        rgba = img.convert("RGBA")
        white = Image.new("RGBA", rgba.size, (255, 255, 255, 255))
        return Image.alpha_composite(white, rgba).convert("L")
    return img.convert("L")


def _read_png(p: Path) -> LoadedMap:
    from PIL import Image

    try:
        with Image.open(p) as img:
            had_alpha = img.mode in ("RGBA", "LA", "PA") or "transparency" in img.info
            grey = np.asarray(_flatten_alpha(img))
    except Exception as e:  # PIL raises many types on corrupt files
        raise MapError(f"map file {str(p)!r} is corrupt or unreadable: {e}") from None
    notes = ["transparent pixels read as free (composited onto white)"] if had_alpha else []
    return LoadedMap(grid=(grey < 128).astype(np.uint8), source=str(p), fmt="PNG", notes=notes)


def _read_npy(p: Path) -> LoadedMap:
    with open(p, "rb") as f:
        if f.read(6) != b"\x93NUMPY":
            raise MapError(f"map file {str(p)!r} is corrupt: not a .npy file")
    try:
        arr = np.load(p, allow_pickle=False)
    except Exception as e:  # numpy raises many types on corrupt files
        raise MapError(f"map file {str(p)!r} is corrupt or unreadable: {e}") from None
    if not isinstance(arr, np.ndarray) or arr.ndim != 2:
        raise MapError(f"{p}: a map must be a 2-D array, got shape {getattr(arr, 'shape', None)}")
    if arr.dtype != bool:
        if not np.issubdtype(arr.dtype, np.number):
            raise MapError(f"{p}: map dtype {arr.dtype} is not numeric")
        values = np.unique(arr)
        if not set(values.tolist()) <= {0, 1}:
            raise MapError(f"{p}: map cells must be 0 (free) or 1 (obstacle), found {values[:5].tolist()}")
    return LoadedMap(grid=arr.astype(np.uint8), source=str(p), fmt="numpy .npy")


# --------------------------------------------------------------------------- dispatch


def read_map(path: str | Path) -> LoadedMap:
    """Read any map file bjot understands, by extension (see MAP_SUFFIXES); raises one-line MapErrors."""
    p = Path(path)
    if not p.exists():
        raise MapError(f"map file {str(p)!r} does not exist")
    if p.is_dir():
        raise MapError(f"map file {str(p)!r} is a folder, not a map file")
    suffix = p.suffix.lower()
    if suffix == ".map":
        return LoadedMap(grid=parse_movingai_map(_read_text(p), source=str(p)), source=str(p), fmt="Moving AI .map")
    if suffix in (".yaml", ".yml"):
        return read_ros_map(p)
    if suffix == ".pgm":
        pixels, maxval = _read_image_pixels(p)
        meta = RosMapMeta(image=p.name, resolution=1.0, origin=(0.0, 0.0, 0.0), negate=False,
                          occupied_thresh=0.65, free_thresh=0.196, mode="trinary")
        loaded = _ros_loaded(pixels, maxval, meta, str(p), "PGM (ROS map_server defaults)")
        loaded.notes.insert(0, "a bare PGM: read with map_server's defaults (negate 0, occupied_thresh 0.65, "
                               "free_thresh 0.196); give its YAML to use its own")
        return loaded
    if suffix == ".npy":
        return _read_npy(p)
    if suffix == ".png":
        return _read_png(p)
    if suffix == ".scen":
        raise MapError(f"map file {str(p)!r} is a Moving AI scenario (tasks), not a map: give the .map it names")
    raise MapError(f"map file {str(p)!r}: unsupported extension {suffix!r} (use {', '.join(MAP_SUFFIXES)})")


# --------------------------------------------------------------------------- crop, downsample, areas


def crop_grid(grid: np.ndarray, crop: tuple[int, int, int, int], source: str = "map") -> np.ndarray:
    """The (x, y, width, height) window of `grid`; raises MapError if it is not inside the map."""
    x, y, w, h = (int(v) for v in crop)
    H, W = grid.shape
    if w < 1 or h < 1:
        raise MapError(f"{source}: world.crop {list(crop)}: width and height must be at least 1")
    if x < 0 or y < 0 or x + w > W or y + h > H:
        raise MapError(f"{source}: world.crop {list(crop)} (x, y, width, height) is not inside the {W}x{H} map")
    return grid[y : y + h, x : x + w].copy()


def downsample_grid(grid: np.ndarray, factor: int) -> np.ndarray:
    """Each `factor` x `factor` block becomes one cell, blocked if any of its cells is (a robot that fits a
    coarse free cell fits every fine cell in it). Edge blocks that the map cuts short count only their cells."""
    if factor < 1:
        raise MapError(f"world.downsample {factor} must be at least 1")
    if factor == 1:
        return grid.copy()
    H, W = grid.shape
    h, w = -(-H // factor), -(-W // factor)
    padded = np.zeros((h * factor, w * factor), dtype=np.uint8)  # padding is free: it never blocks a block
    padded[:H, :W] = grid
    return padded.reshape(h, factor, w, factor).max(axis=(1, 3)).astype(np.uint8)


def free_areas(grid: np.ndarray, *, corner_cutting: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(labels, sizes): every free cell's connected area under the move rule (-1 on obstacles), areas
    numbered largest first. Without corner cutting a diagonal move needs both orthogonal cells free, so it
    joins nothing that two straight moves do not: the areas are the 4-connected ones; with it, 8-connected."""
    free = np.asarray(grid) == 0
    h, w = free.shape
    # Union-find over cell indices, vectorised per neighbour direction.
    parent = np.arange(h * w, dtype=np.int64)

    def find(a: np.ndarray) -> np.ndarray:
        root = parent[a]
        while True:
            nxt = parent[root]
            if np.array_equal(nxt, root):
                return root
            root = nxt

    idx = np.arange(h * w, dtype=np.int64).reshape(h, w)
    pairs = [(free[:, :-1] & free[:, 1:], idx[:, :-1], idx[:, 1:]),
             (free[:-1, :] & free[1:, :], idx[:-1, :], idx[1:, :])]
    if corner_cutting:
        pairs += [(free[:-1, :-1] & free[1:, 1:], idx[:-1, :-1], idx[1:, 1:]),
                  (free[:-1, 1:] & free[1:, :-1], idx[:-1, 1:], idx[1:, :-1])]
    edges_a = np.concatenate([a[m] for m, a, _ in pairs]) if pairs else np.zeros(0, np.int64)
    edges_b = np.concatenate([b[m] for m, _, b in pairs]) if pairs else np.zeros(0, np.int64)
    while len(edges_a):
        ra, rb = find(edges_a), find(edges_b)
        differ = ra != rb
        if not differ.any():
            break
        ra, rb = ra[differ], rb[differ]
        lo, hi = np.minimum(ra, rb), np.maximum(ra, rb)
        # Hook the larger root onto the smaller; conflicting hooks resolve over the next rounds.
        np.minimum.at(parent, hi, lo)
        # Compress every path fully so find() stays short.
        while True:
            grand = parent[parent]
            if np.array_equal(grand, parent):
                break
            parent[:] = grand
        edges_a, edges_b = edges_a[differ], edges_b[differ]
    roots = find(idx.ravel()).reshape(h, w)
    labels = np.full((h, w), -1, dtype=np.int64)
    if not free.any():
        return labels, np.zeros(0, dtype=np.int64)
    uniq, inverse, counts = np.unique(roots[free], return_inverse=True, return_counts=True)
    order = np.argsort(-counts, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    labels[free] = rank[inverse]
    return labels, counts[order].astype(np.int64)


# --------------------------------------------------------------------------- the committed benchmark maps


_ROOMS_512 = re.compile(r"^\d+room_\d+$")
_CITY = re.compile(r"^(Berlin|Boston|Denver|London|Milan|Moscow|NewYork|Paris|Shanghai|Sydney)_\d+_\d+$")
# Dragon Age: Origins (arena, brc, den, hrt, isound, lak, orz, ost, rmtst), Dragon Age 2 (ht_, lt_, w_) and
# Baldur's Gate II (AR0xxxSR) level names.
_GAME = re.compile(r"^(arena\d*|brc\d+\w*|den\d+\w*|hrt\d+\w*|isound\d+|lak\d+\w*|orz\d+\w*|ost\d+\w*|"
                   r"rmtst\d*|combat\d*|ht_\w+|lt_\w+|w_\w+|AR\d+SR)$")


def benchmark_kind(name: str) -> str:
    """The kind of a Moving AI benchmark map by its name (file name or stem): maze, room, warehouse,
    random, empty, city or game; 'other' for a name it does not know."""
    stem = Path(name).name
    for suffix in (".map", ".scen", ".yaml", ".yml", ".pgm", ".png", ".npy"):
        if stem.lower().endswith(suffix):
            stem = stem[: -len(suffix)]
    low = stem.lower()
    for kind in ("maze", "room", "warehouse", "random", "empty"):
        if low.startswith(kind):
            return kind
    if _ROOMS_512.match(low):  # the 512×512 room set names rooms by their size first: 8room_000, 64room_009
        return "room"
    if _CITY.match(stem):
        return "city"
    if _GAME.match(stem):
        return "game"
    return "other"


def benchmark_maps(directory: str | Path | None = None) -> list[tuple[str, str, Path]]:
    """The public benchmark maps committed in benchmarks/maps/movingai: (name, kind, path), sorted by kind
    then name. Every one reads with `read_map`."""
    d = Path(directory) if directory is not None else BENCHMARK_DIR
    rows = [(p.stem, benchmark_kind(p.stem), p) for p in sorted(d.glob("*.map"))]
    order = {k: i for i, k in enumerate(BENCHMARK_KINDS)}
    return sorted(rows, key=lambda r: (order.get(r[1], len(order)), r[0]))
