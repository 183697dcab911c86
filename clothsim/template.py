"""The cloth template: rest shape, material coordinates and topology, fixed for every episode.

A `Template` is the one description of the cloth every layer shares (DESIGN.md "Template"): rest positions (N, 3),
material coordinates `uv` (N, 2) in metres (so |u_i - u_j| is the rest distance on the flat cloth), triangles and the
unique undirected material edges. The default is SoftGym's 40 x 40 particle square at 0.00625 m spacing; users can
bring their own OBJ/PLY garment through trimesh.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from clothsim.fileio import write_atomically

MESH_SUFFIXES = (".obj", ".ply")


# ------------------------------------------------------------------------------------------------
#                                      Template
# ------------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Template:
    """Rest shape + topology of the cloth. Arrays are read-only numpy views; vertex order never changes."""

    rest_positions: np.ndarray  # (N, 3) float32, metres, y up
    uv: np.ndarray  # (N, 2) float32, material coordinates in metres
    faces: np.ndarray  # (F, 3) int32, counter-clockwise seen from +y for the grid
    edges: np.ndarray  # (E, 2) int32, unique, i < j, lexicographically sorted

    def __post_init__(self) -> None:
        rest = np.ascontiguousarray(self.rest_positions, dtype=np.float32)
        uv = np.ascontiguousarray(self.uv, dtype=np.float32)
        faces = np.ascontiguousarray(self.faces, dtype=np.int32)
        edges = np.ascontiguousarray(self.edges, dtype=np.int32)
        _validate(rest, uv, faces, edges)
        for name, arr in (("rest_positions", rest), ("uv", uv), ("faces", faces), ("edges", edges)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def num_vertices(self) -> int:
        return int(self.rest_positions.shape[0])

    @property
    def rest_lengths(self) -> np.ndarray:
        """(E,) float32 rest length of every material edge (from the rest shape)."""
        d = self.rest_positions[self.edges[:, 1]] - self.rest_positions[self.edges[:, 0]]
        return np.linalg.norm(d, axis=1).astype(np.float32)

    def template_hash(self) -> str:
        """sha256 over the arrays' bytes (shapes and dtypes included), so any change of the cloth changes it."""
        h = hashlib.sha256()
        for arr in (self.rest_positions, self.uv, self.faces, self.edges):
            h.update(f"{arr.dtype.str}{arr.shape}".encode())
            h.update(arr.tobytes())
        return h.hexdigest()

    # --------------------------------------------------------------------------------------------
    # npz round-trip (what the dataset stores next to its shards)

    def to_npz(self, path: str | os.PathLike) -> Path:
        path = Path(path)

        def save(tmp: Path) -> None:
            with open(tmp, "wb") as f:  # a file object: np.savez given a path would append its own ".npz"
                np.savez(f, rest_positions=self.rest_positions, uv=self.uv, faces=self.faces, edges=self.edges)

        write_atomically(path, save)
        return path

    @classmethod
    def from_npz(cls, path: str | os.PathLike) -> Template:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"template file not found: {path}")
        try:
            data = np.load(path)
        except (ValueError, OSError, EOFError) as exc:  # not an .npz (np.load takes other bytes for a pickle)
            raise ValueError(f"template file {path} is not an .npz archive of arrays: {exc}") from None
        if not hasattr(data, "files"):
            raise ValueError(f"template file {path} holds one array, not a template's .npz archive")
        with data:
            missing = {"rest_positions", "uv", "faces", "edges"} - set(data.files)
            if missing:
                raise ValueError(f"template file {path} lacks arrays {sorted(missing)}")
            return cls(data["rest_positions"], data["uv"], data["faces"], data["edges"])


# ------------------------------------------------------------------------------------------------
#                                      Construction
# ------------------------------------------------------------------------------------------------

def grid_template(nx: int = 40, ny: int = 40, spacing: float = 0.00625) -> Template:
    """A flat nx x ny vertex grid in the x-z plane at y = 0, centred on the origin; vertex i = row * nx + col."""
    if int(nx) != nx or int(ny) != ny or nx < 2 or ny < 2:
        raise ValueError(f"grid needs at least 2 x 2 vertices, got nx={nx}, ny={ny}")
    if not np.isfinite(spacing) or spacing <= 0:
        raise ValueError(f"grid spacing must be positive, got {spacing}")
    nx, ny = int(nx), int(ny)
    col, row = np.meshgrid(np.arange(nx), np.arange(ny))  # (ny, nx)
    x = (col.ravel() - (nx - 1) / 2.0) * spacing
    z = (row.ravel() - (ny - 1) / 2.0) * spacing
    rest = np.stack([x, np.zeros_like(x), z], axis=1).astype(np.float32)
    # Quad (r, c) -> triangles (i, i+nx, i+1), (i+1, i+nx, i+nx+1): (z-step) x (x-step) = +y normal.
    i = (np.arange(ny - 1)[:, None] * nx + np.arange(nx - 1)[None, :]).ravel()
    faces = np.concatenate([np.stack([i, i + nx, i + 1], 1), np.stack([i + 1, i + nx, i + nx + 1], 1)])
    return Template(rest, rest[:, [0, 2]].copy(), faces, edges_from_faces(faces))


def edges_from_faces(faces: np.ndarray) -> np.ndarray:
    """Unique undirected edges (i < j), lexicographically sorted, of a triangle list."""
    faces = np.asarray(faces, dtype=np.int64)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.sort(e, axis=1)
    e = np.unique(e, axis=0)  # unique also sorts rows lexicographically
    return e.astype(np.int32)


def load_template(path: str | os.PathLike) -> Template:
    """Load an OBJ/PLY triangle mesh. UVs are used (rescaled to metres) when present, else a flattening of the rest
    shape onto its best-fit plane."""
    import trimesh

    path = Path(path)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise ValueError(f"template mesh must be .obj or .ply, got '{path.suffix or path.name}'")
    if not path.is_file():
        raise FileNotFoundError(f"template mesh not found: {path}")
    if path.suffix.lower() == ".obj":  # OBJ is text: bytes that are not would send trimesh guessing an encoding
        try:
            path.read_bytes().decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ValueError(f"{path} is not an OBJ mesh (not UTF-8 text at byte {exc.start})") from None
    try:
        mesh = trimesh.load(path, force="mesh", process=False, maintain_order=True)
    except Exception as exc:  # trimesh raises many types on malformed files
        raise ValueError(f"cannot read mesh {path}: {exc}") from None
    vertices = np.asarray(getattr(mesh, "vertices", np.zeros((0, 3))), dtype=np.float64)
    faces = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), dtype=np.int64)
    if len(vertices) == 0 or len(faces) == 0:
        raise ValueError(f"mesh {path} is empty (no vertices or faces)")
    uv = None
    visual_uv = getattr(getattr(mesh, "visual", None), "uv", None)
    if visual_uv is not None and len(visual_uv) == len(vertices):
        uv = _uv_in_metres(vertices, faces, np.asarray(visual_uv, dtype=np.float64))
    if uv is None:
        uv = _flatten_to_plane(vertices)
    return Template(vertices.astype(np.float32), uv.astype(np.float32), faces, edges_from_faces(faces))


def save_template(template: Template, path: str | os.PathLike) -> Path:
    """Write the template as OBJ (with UVs = material coordinates) or PLY, atomically."""
    import trimesh

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise ValueError(f"template mesh must be .obj or .ply, got '{path.suffix or path.name}'")
    mesh = trimesh.Trimesh(template.rest_positions.astype(np.float64), template.faces, process=False)
    if suffix == ".obj":
        mesh.visual = trimesh.visual.TextureVisuals(uv=template.uv.astype(np.float64))
        text = trimesh.exchange.obj.export_obj(mesh, include_texture=True, include_normals=False, digits=9)
        write_atomically(path, lambda tmp: tmp.write_bytes(text.encode()))
    else:
        data = trimesh.exchange.ply.export_ply(mesh, encoding="binary", include_attributes=False)
        write_atomically(path, lambda tmp: tmp.write_bytes(data))
    return path


# ------------------------------------------------------------------------------------------------
#                                      Helpers
# ------------------------------------------------------------------------------------------------

def _validate(rest: np.ndarray, uv: np.ndarray, faces: np.ndarray, edges: np.ndarray) -> None:
    if rest.ndim != 2 or rest.shape[1] != 3 or rest.shape[0] == 0:
        raise ValueError(f"template is empty or malformed: rest_positions has shape {rest.shape}, need (N>0, 3)")
    n = rest.shape[0]
    if uv.shape != (n, 2):
        raise ValueError(f"template uv has shape {uv.shape}, need ({n}, 2)")
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.shape[0] == 0:
        raise ValueError(f"template has no triangles: faces has shape {faces.shape}")
    if faces.min() < 0 or faces.max() >= n:
        raise ValueError(f"template faces index vertices outside [0, {n})")
    if not (np.isfinite(rest).all() and np.isfinite(uv).all()):
        raise ValueError("template has non-finite rest positions or uv")
    if np.any((faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 0] == faces[:, 2])):
        raise ValueError("template is degenerate: a face repeats a vertex")
    p = rest.astype(np.float64)
    area2 = np.linalg.norm(np.cross(p[faces[:, 1]] - p[faces[:, 0]], p[faces[:, 2]] - p[faces[:, 0]]), axis=1)
    if np.any(area2 <= 1e-12 * max(1.0, float(np.ptp(p, axis=0).max()) ** 2)):
        raise ValueError(f"template is degenerate: {int((area2 <= 1e-12).sum()) or 1} face(s) with zero area")
    if len(np.unique(faces)) != n:
        raise ValueError(f"template has {n - len(np.unique(faces))} vertices used by no face")
    if edges.ndim != 2 or edges.shape[1] != 2 or edges.shape[0] == 0:
        raise ValueError(f"template edges have shape {edges.shape}, need (E>0, 2)")
    if not np.array_equal(edges, edges_from_faces(faces)):
        raise ValueError("template edges are not the unique sorted edges of its faces")
    lengths = np.linalg.norm(p[edges[:, 1]] - p[edges[:, 0]], axis=1)
    if np.any(lengths <= 0):
        raise ValueError("template is degenerate: an edge has zero rest length")


def _uv_in_metres(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray) -> np.ndarray | None:
    """Scale texture coordinates so uv distances match rest edge lengths (least squares); None if unusable."""
    e = edges_from_faces(faces)
    d_uv = np.linalg.norm(uv[e[:, 1]] - uv[e[:, 0]], axis=1)
    d_xyz = np.linalg.norm(vertices[e[:, 1]] - vertices[e[:, 0]], axis=1)
    if not np.isfinite(uv).all() or np.any(d_uv <= 0):
        return None
    scale = float(np.dot(d_uv, d_xyz) / np.dot(d_uv, d_uv))
    return (uv - uv.min(axis=0)) * scale


def _flatten_to_plane(vertices: np.ndarray) -> np.ndarray:
    """Material coordinates from the rest shape: projection onto the two main axes of the point cloud."""
    centred = vertices - vertices.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    return centred @ vt[:2].T
