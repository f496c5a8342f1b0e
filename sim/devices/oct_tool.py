"""Meshes of the I/A (irrigation/aspiration) tips that the simulated OCT images.

The tip is built in the TOOL frame: the apex of the closed end at the origin, the shaft
along -z (the tool axis +z points from the shaft to the tip). It is a thin-walled
cannula: an outer cylinder with a rounded (ellipsoidal) closed end, an inner lumen of
the same shape, and a round aspiration port through the wall on the +x side (turned by
``port_azimuth_rad`` about z) that opens into the lumen. The port is a real recess: a
ray entering it meets the far wall of the lumen, not a painted patch.

No boolean engine is needed: the surface is built directly as one closed,
consistently wound triangle mesh (sphere topology: outer skin, port wall, lumen), with
structured grids on the surfaces of revolution and an O-grid around each end of the
port. ``python -m sim.devices.oct_tool`` rewrites the STL files in ``scenes/iriss/assets/``;
sources of every dimension are in that folder's README.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from calib.errors import CalibError
from calib.io import atomic_write_bytes
from scenes import scene_dir

ASSETS_DIR = scene_dir("iriss") / "assets"


class ToolGeometryError(CalibError):
    """An I/A tip description that cannot be built (port too large, wall too thin...)."""


@dataclass(frozen=True)
class IATip:
    """Dimensions of an I/A tip [m, rad].

    Attributes:
        name: File stem of the STL in ``scenes/iriss/assets/``.
        outer_diameter_m: Shaft outer diameter.
        inner_diameter_m: Lumen diameter.
        cap_length_m: Semi-axis of the ellipsoidal closed end along the tool axis
            (= outer radius for a hemisphere); the cylinder ends at z = -cap_length_m.
        port_diameter_m: Diameter of the aspiration port.
        port_offset_m: Distance from the apex to the port centre along -z.
        port_azimuth_rad: Direction of the port about the tool z axis (0: +x).
        shaft_length_m: Modelled length (apex to the closed back end).
    """

    name: str
    outer_diameter_m: float
    inner_diameter_m: float
    cap_length_m: float
    port_diameter_m: float
    port_offset_m: float
    port_azimuth_rad: float = 0.0
    shaft_length_m: float = 0.010

    @property
    def radius_m(self) -> float:
        return self.outer_diameter_m / 2

    @property
    def wall_m(self) -> float:
        return (self.outer_diameter_m - self.inner_diameter_m) / 2


# 20 G cannula (ISO 9626 nominal OD 0.9 mm, = the tool shaft of world.toml), 0.1 mm wall,
# hemispherical end, the common 0.3 mm aspiration port 0.8 mm behind the apex.
IA_TIP = IATip(
    name="ia_tip",
    outer_diameter_m=0.9e-3,
    inner_diameter_m=0.7e-3,
    cap_length_m=0.45e-3,
    port_diameter_m=0.3e-3,
    port_offset_m=0.8e-3,
)

# The tool of the exchanged cartridge (7.2): a 23 G bimanual-style tip (ISO 9626 nominal
# OD 0.6 mm), 0.1 mm wall, a longer bullet-shaped end, a 0.25 mm port 0.9 mm back.
IA_TIP_EXCHANGED = IATip(
    name="ia_tip_exchanged",
    outer_diameter_m=0.6e-3,
    inner_diameter_m=0.4e-3,
    cap_length_m=0.4e-3,
    port_diameter_m=0.25e-3,
    port_offset_m=0.9e-3,
)

TIPS = {t.name: t for t in (IA_TIP, IA_TIP_EXCHANGED)}

# Mesh resolution: ~25 um between nodes around and along the rounded parts (the OCT's
# lateral resolution); facet sagitta R (1 - cos(pi / n)) stays below 0.2 um.
_N_THETA_REST = 144
_N_PATCH = 24  # cells along each side of the square patch around the port
_N_OGRID = 6  # rings between the port rim and the patch boundary
_N_WALL = 3  # rings along the port wall
_N_CAP = 32  # rings on the closed end
_MAX_DZ = 0.5e-3  # ring spacing along the plain shaft


def _check(tip: IATip) -> float:
    """Validate the dimensions; return the half-width of the square patch around the port [m]."""
    R, Ri, rp = tip.radius_m, tip.inner_diameter_m / 2, tip.port_diameter_m / 2
    problems = []
    if not 0 < Ri < R:
        problems.append(f"inner diameter {tip.inner_diameter_m} must be in (0, outer diameter {tip.outer_diameter_m})")
    if not 0 < rp < Ri:
        problems.append(f"port diameter {tip.port_diameter_m} must be in (0, inner diameter {tip.inner_diameter_m})")
    if tip.cap_length_m <= tip.wall_m:
        problems.append(f"cap length {tip.cap_length_m} must exceed the wall {tip.wall_m}")
    a = min(1.6 * rp, 0.5 * (tip.port_offset_m - tip.cap_length_m))
    if a <= 1.05 * rp:
        problems.append(
            f"port centre {tip.port_offset_m} behind the apex leaves no room between the port "
            f"(radius {rp}) and the closed end (cap length {tip.cap_length_m})"
        )
    elif 0 < rp < Ri and (Ri * math.asin(rp / Ri) >= 0.95 * a or a / Ri >= math.pi / 2):
        problems.append(f"port diameter {tip.port_diameter_m} too large for the lumen {tip.inner_diameter_m}")
    if tip.shaft_length_m < tip.port_offset_m + 2 * a + tip.wall_m:
        problems.append(f"shaft length {tip.shaft_length_m} too short for the port at {tip.port_offset_m}")
    if problems:
        raise ToolGeometryError(f"I/A tip {tip.name!r}: " + "; ".join(problems))
    return a


class _Builder:
    def __init__(self) -> None:
        self.vertices: list[np.ndarray] = []
        self.faces: list[np.ndarray] = []
        self.n = 0

    def add_vertices(self, v: np.ndarray) -> np.ndarray:
        v = np.asarray(v, dtype=float).reshape(-1, 3)
        idx = np.arange(self.n, self.n + len(v))
        self.vertices.append(v)
        self.n += len(v)
        return idx

    def add_faces(self, f: np.ndarray) -> None:
        self.faces.append(np.asarray(f, dtype=np.int64).reshape(-1, 3))


def _quads(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Two triangles per quad a-b-c-d (counterclockwise seen from the outward side)."""
    return np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])


def _surface(
    bld: _Builder, radius: float, z_equator: float, cap: float, z_back: float,
    z_port: float, half_z: float, half_theta: float, rim_y: np.ndarray, rim_z: np.ndarray,
) -> np.ndarray:
    """A closed-ended surface of revolution about z with a hole for the port.

    Profile: a cylinder of ``radius`` from ``z_back`` to ``z_equator``, an ellipsoidal
    end of semi-axes (radius, cap) on top, a flat disc closing the back. The square
    patch |theta| <= half_theta, |z - z_port| <= half_z (port towards +x) is replaced
    by an O-grid from its boundary to the rim loop (rim_y, rim_z) on this surface.
    Faces are wound with normals pointing away from the axis.

    Returns:
        Vertex indices of the rim loop, in the order of (rim_y, rim_z).
    """
    m = _N_PATCH
    lo, hi = z_port - half_z, z_port + half_z
    z_nodes = np.concatenate(
        [
            np.linspace(z_back, lo, max(2, math.ceil((lo - z_back) / _MAX_DZ) + 1))[:-1],
            np.linspace(lo, hi, m + 1),
            np.linspace(hi, z_equator, max(2, math.ceil((z_equator - hi) / 50e-6) + 1))[1:],
        ]
    )
    k0 = int(np.searchsorted(z_nodes, lo - 1e-12))
    beta = np.linspace(0, math.pi / 2, _N_CAP + 1)[1:-1]
    ring_r = np.concatenate([np.full(len(z_nodes), radius), radius * np.cos(beta)])
    ring_z = np.concatenate([z_nodes, z_equator + cap * np.sin(beta)])
    theta = np.concatenate(
        [
            np.linspace(-half_theta, half_theta, m + 1),
            np.linspace(half_theta, 2 * math.pi - half_theta, _N_THETA_REST + 1)[1:-1],
        ]
    )
    nt, nr = len(theta), len(ring_z)
    grid = bld.add_vertices(
        np.stack(
            [
                ring_r[:, None] * np.cos(theta)[None, :],
                ring_r[:, None] * np.sin(theta)[None, :],
                np.broadcast_to(ring_z[:, None], (nr, nt)),
            ],
            -1,
        )
    ).reshape(nr, nt)
    k = np.arange(nr - 1)[:, None]
    i = np.arange(nt)[None, :]
    keep = ~((k >= k0) & (k < k0 + m) & (i < m))
    kk, ii = np.broadcast_to(k, keep.shape)[keep], np.broadcast_to(i, keep.shape)[keep]
    i1 = (ii + 1) % nt
    bld.add_faces(_quads(grid[kk, ii], grid[kk, i1], grid[kk + 1, i1], grid[kk + 1, ii]))
    # closed end and back disc
    pole = bld.add_vertices(np.array([0.0, 0.0, z_equator + cap]))[0]
    top = grid[-1]
    bld.add_faces(np.stack([top, np.roll(top, -1), np.full(nt, pole)], -1))
    centre = bld.add_vertices(np.array([0.0, 0.0, z_back]))[0]
    bottom = grid[0]
    bld.add_faces(np.stack([np.full(nt, centre), np.roll(bottom, -1), bottom], -1))
    # the patch boundary, counterclockwise in (theta, z) = seen from outside
    rows, cols = np.arange(k0, k0 + m + 1), np.arange(m + 1)
    loop = np.concatenate(
        [grid[k0, cols[:-1]], grid[rows[:-1], m], grid[k0 + m, cols[::-1][:-1]], grid[rows[::-1][:-1], 0]]
    )
    # O-grid: rings interpolated in (theta, z) from the rim (s = 0) to the loop (s = 1)
    rim_theta = np.arcsin(rim_y / radius)
    loop_theta = np.concatenate(
        [theta[cols[:-1]], np.full(m, theta[m]), theta[cols[::-1][:-1]], np.full(m, theta[0])]
    )
    loop_z = np.concatenate(
        [np.full(m, z_nodes[k0]), z_nodes[rows[:-1]], np.full(m, z_nodes[k0 + m]), z_nodes[rows[::-1][:-1]]]
    )
    rings = [bld.add_vertices(np.stack([radius * np.cos(rim_theta), radius * np.sin(rim_theta), rim_z], -1))]
    for s in np.linspace(0, 1, _N_OGRID + 1)[1:-1]:
        th = rim_theta + s * (loop_theta - rim_theta)
        z = rim_z + s * (loop_z - rim_z)
        rings.append(bld.add_vertices(np.stack([radius * np.cos(th), radius * np.sin(th), z], -1)))
    rings.append(loop)
    for inner, outer in zip(rings[:-1], rings[1:], strict=True):
        bld.add_faces(_quads(inner, outer, np.roll(outer, -1), np.roll(inner, -1)))
    return rings[0]


def ia_tip_mesh(tip: IATip = IA_TIP) -> trimesh.Trimesh:
    """The closed surface of an I/A tip in the tool frame [m].

    Returns:
        A watertight, consistently wound mesh (normals out of the metal).
    """
    half_z = _check(tip)
    R, Ri, rp, t = tip.radius_m, tip.inner_diameter_m / 2, tip.port_diameter_m / 2, tip.wall_m
    z_eq, z_port, L = -tip.cap_length_m, -tip.port_offset_m, tip.shaft_length_m
    m = _N_PATCH
    # rim parameter: the direction of each patch-boundary node in normalized patch
    # coordinates, the same for the outer and the inner surface, so the rims match
    s = np.linspace(-1, 1, m + 1)
    u = np.concatenate([s[:-1], np.ones(m), s[::-1][:-1], -np.ones(m)])
    v = np.concatenate([-np.ones(m), s[:-1], np.ones(m), s[::-1][:-1]])
    alpha = np.arctan2(v, u)
    rim_y, rim_z = rp * np.cos(alpha), z_port + rp * np.sin(alpha)

    bld = _Builder()
    outer_rim = _surface(bld, R, z_eq, tip.cap_length_m, -L, z_port, half_z, half_z / R, rim_y, rim_z)
    n_outer_faces = sum(len(f) for f in bld.faces)
    inner_rim = _surface(
        bld, Ri, z_eq, tip.cap_length_m - t, -L + t, z_port, half_z, half_z / Ri, rim_y, rim_z
    )
    # the lumen's normals point towards the axis (out of the metal): flip its faces
    faces = np.concatenate(bld.faces)
    faces[n_outer_faces:] = faces[n_outer_faces:, ::-1]
    bld.faces = [faces]
    # port wall: straight along x from the outer rim to the inner rim
    rings = [outer_rim]
    x_o, x_i = np.sqrt(R**2 - rim_y**2), np.sqrt(Ri**2 - rim_y**2)
    for f in np.linspace(0, 1, _N_WALL + 1)[1:-1]:
        rings.append(bld.add_vertices(np.stack([x_o + f * (x_i - x_o), rim_y, rim_z], -1)))
    rings.append(inner_rim)
    for a, b in zip(rings[:-1], rings[1:], strict=True):
        bld.add_faces(_quads(a, np.roll(a, -1), np.roll(b, -1), b))

    vertices = np.concatenate(bld.vertices)
    c, s_ = math.cos(tip.port_azimuth_rad), math.sin(tip.port_azimuth_rad)
    vertices = vertices @ np.array([[c, s_, 0.0], [-s_, c, 0.0], [0.0, 0.0, 1.0]])
    mesh = trimesh.Trimesh(vertices, np.concatenate(bld.faces), process=True)
    if not (mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0):
        raise ToolGeometryError(f"I/A tip {tip.name!r}: the built surface is not closed and outward")
    return mesh


def write_meshes(directory: Path = ASSETS_DIR) -> list[Path]:
    """Write ``<name>.stl`` (binary, metres) for every tip in :data:`TIPS`."""
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for tip in TIPS.values():
        data = ia_tip_mesh(tip).export(file_type="stl")
        assert isinstance(data, bytes)  # trimesh's binary STL
        paths.append(atomic_write_bytes(directory / f"{tip.name}.stl", data))
    return paths


def load_tip(name: str = "ia_tip", directory: Path | None = None) -> trimesh.Trimesh:
    """Load a committed tip mesh (tool frame, metres) from ``directory`` (default: the IRISS
    scene's assets, an edited ``--scenes`` copy's when one is read).

    Raises:
        ToolGeometryError: an unknown tip, or its mesh file missing (trimesh took the missing
            path for mesh data: an internal AttributeError, the bench audit of 2026-12-24).
    """
    if name not in TIPS:
        raise ToolGeometryError(f"unknown I/A tip {name!r}; known: {', '.join(TIPS)}")
    path = (scene_dir("iriss") / "assets" if directory is None else Path(directory)) / f"{name}.stl"
    if not path.is_file():
        raise ToolGeometryError(f"{path}: no such file: the mesh of the {name} tip the OCT images "
                                "(sim/devices/oct_tool.py writes it)")
    return trimesh.load_mesh(path, file_type="stl")


if __name__ == "__main__":
    for p in write_meshes():
        print(p)
