"""OCT tool localization (thesis 5.4): each step on clouds with known answers, the
pipeline on volumes rendered here, and the volume file contract.

Clouds and volumes come from an analytic ray caster: a tool (cylinder of radius r with
a flat or hemispherical end) seen by parallel A-lines along +z of {m}; the first hit of
each A-line is the surface point, as the OCT sees it (upper half of the shaft at most).
"""

from __future__ import annotations

import importlib
import json
import zipfile

import numpy as np
import pytest

from calib.errors import CalibError
from calib.oct import (
    BoxOptions,
    CylinderOptions,
    LocalizationError,
    LocalizationOptions,
    OCTVolume,
    TipOptions,
    VolumeError,
    bounding_box,
    cumulative_percentage,
    estimate_tip,
    extract_surface,
    fit_cylinder,
    load_volume,
    localize,
    localize_each,
    peak_bounds,
    save_volume,
    split_shaft,
)

R = 0.45e-3  # shaft radius: the 0.9 mm I/A tip of scenes/iriss [m]
EZ = np.array([0.0, 0.0, 1.0])


def unit_axis(azimuth_deg: float, polar_deg: float) -> np.ndarray:
    """Unit vector at ``polar_deg`` from +z (the lens axis), ``azimuth_deg`` about it."""
    az, pol = np.deg2rad(azimuth_deg), np.deg2rad(polar_deg)
    return np.array([np.cos(az) * np.sin(pol), np.sin(az) * np.sin(pol), np.cos(pol)])


def first_hit(x, y, end_m, axis, radius, end="flat", length=20e-3, cap_length=None):
    """Depth z of the first hit of the rays (x, y, -inf) -> +z on the tool, NaN if none.

    The tool is the cylinder of ``radius`` around the line through ``end_m`` along the
    unit ``axis`` (towards the tip), from ``end_m - length * axis`` to ``end_m``,
    closed at ``end_m`` by a flat face or a rounded end centred there: a half-ellipsoid
    reaching ``cap_length`` along the axis (default ``radius``: a hemisphere).
    """
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    w0 = np.stack([x - end_m[0], y - end_m[1], np.full_like(x, -end_m[2])], axis=-1)
    wa = w0 @ a
    ww = np.einsum("...i,...i", w0, w0)
    A = 1 - a[2] ** 2  # distance^2 to the axis along the ray: A t^2 + B t + C + r^2
    B = 2 * (w0[..., 2] - wa * a[2])
    C = ww - wa**2 - radius**2
    disc = B * B - 4 * A * C
    with np.errstate(invalid="ignore"):
        t = (-B - np.sqrt(disc)) / (2 * A)  # entry into the infinite cylinder
    s = wa + t * a[2]
    hits = [np.where((disc >= 0) & (s <= 0) & (s >= -length), t, np.inf)]
    if end == "flat":
        if abs(a[2]) > 1e-12:  # a face parallel to the rays is never hit
            with np.errstate(divide="ignore", invalid="ignore"):
                t = -wa / a[2]
            wt = w0 + t[..., None] * EZ
            hits.append(np.where(np.einsum("...i,...i", wt, wt) <= radius**2, t, np.inf))
    else:  # |w_perp|^2 / r^2 + (w . a)^2 / c^2 = 1 along w = w0 + t e_z
        c = radius if cap_length is None else cap_length
        qa = (1 - a[2] ** 2) / radius**2 + a[2] ** 2 / c**2
        qb = 2 * (w0[..., 2] - wa * a[2]) / radius**2 + 2 * wa * a[2] / c**2
        qc = (ww - wa**2) / radius**2 + wa**2 / c**2 - 1
        d2 = qb * qb - 4 * qa * qc
        with np.errstate(invalid="ignore"):
            t = (-qb - np.sqrt(d2)) / (2 * qa)
        hits.append(np.where((d2 >= 0) & (wa + t * a[2] >= 0), t, np.inf))
    z = np.minimum(*hits)
    return np.where(np.isfinite(z), z, np.nan)


def surface_cloud(end_m, axis, grid_m, x_range, y_range, end="flat", noise_m=0.0, rng=None, length=20e-3):
    """Surface points on a lateral grid (one per A-line), depth noise ``noise_m``."""
    X, Y = np.meshgrid(np.arange(*x_range, grid_m), np.arange(*y_range, grid_m))
    Z = first_hit(X, Y, np.asarray(end_m, float), axis, R, end, length)
    ok = np.isfinite(Z)
    P = np.column_stack([X[ok], Y[ok], Z[ok]])
    if noise_m:
        P[:, 2] += rng.normal(0, noise_m, ok.sum())
    return P


def render_volume(shape, spacing, end_m, axis, end="flat", noise=8.0, bg=30.0, peak=170.0, rng=None,
                  cap_length=None, radius=R):
    """A V-scan (default axes: B-scans along y, A-lines along x, depth along z).

    Each A-line that meets the tool (:func:`first_hit`) gets a return of height ``peak``
    with a Gaussian axial profile (sigma one depth sample) at its first hit; all samples
    get the background ``bg`` plus normal noise; origin (0, 0, 0).
    """
    n_b, n_a, n_z = shape
    i, j = np.meshgrid(np.arange(n_b), np.arange(n_a), indexing="ij")
    z = first_hit(j * spacing[1], i * spacing[0], np.asarray(end_m, float), axis, radius, end, cap_length=cap_length)
    kz = z / spacing[2]
    vol = (rng.normal(bg, noise, shape) if noise else np.full(shape, bg)).astype(np.float32)
    hit = np.isfinite(kz) & (kz >= 0) & (kz < n_z)
    ii, jj, k0 = *np.nonzero(hit), kz[hit]
    for dk in range(-4, 5):
        kk = np.round(k0).astype(int) + dk
        ok = (kk >= 0) & (kk < n_z)
        vol[ii[ok], jj[ok], kk[ok]] += peak * np.exp(-0.5 * (kk[ok] - k0[ok]) ** 2)
    return OCTVolume(np.clip(np.round(vol), 0, 255).astype(np.uint8), spacing, np.zeros(3), (1, 0, 2))


def angle_deg(u, v):
    return float(np.degrees(np.arccos(np.clip(u @ v / np.linalg.norm(u) / np.linalg.norm(v), -1, 1))))


def distance_to_line(p, point, axis):
    w = p - point
    return float(np.linalg.norm(w - (w @ axis) * axis))


# ---------------------------------------------------------------- volume file contract

# A small volume: 128 x 128 A-lines at 25 um (3.2 mm, the thesis' 25 um lateral
# precision), 512 depth samples at 5 um (2.56 mm).
SHAPE = (128, 128, 512)
SPACING = np.array([25e-6, 25e-6, 5e-6])


def _random_volume(rng, axes=(1, 0, 2)):
    return OCTVolume(
        rng.integers(0, 256, (5, 7, 11), dtype=np.uint8),
        np.array([25e-6, 20e-6, 3.4e-6]),
        rng.normal(0, 1e-3, 3),
        axes,
    )


@pytest.mark.parametrize("axes", [(1, 0, 2), (0, 1, 2), (2, 0, 1)])
def test_save_load_round_trip_is_exact(tmp_path, rng, axes):
    vol = _random_volume(rng, axes)
    path = tmp_path / "scan.npz"
    save_volume(path, vol)
    back = load_volume(path)
    assert back.volume.dtype == np.uint8 and back.axes.dtype == np.int64
    np.testing.assert_array_equal(back.volume, vol.volume)
    np.testing.assert_array_equal(back.spacing_m, vol.spacing_m)
    np.testing.assert_array_equal(back.origin_m, vol.origin_m)
    np.testing.assert_array_equal(back.axes, vol.axes)
    assert [p.name for p in tmp_path.iterdir()] == ["scan.npz"]  # no temporary left


def test_save_writes_exactly_the_given_name_and_replaces(tmp_path, rng):
    path = tmp_path / "scan.vol"
    save_volume(path, _random_volume(rng))
    second = _random_volume(rng)
    save_volume(path, second)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scan.vol"]
    np.testing.assert_array_equal(load_volume(path).volume, second.volume)


def test_to_m_follows_the_documented_formula_and_inverts(rng):
    vol = _random_volume(rng)  # axes (1, 0, 2): i -> y, j -> x, k -> z
    idx = rng.uniform(0, 10, (6, 3))
    e = np.eye(3)
    expected = vol.origin_m + sum(
        idx[:, [r]] * vol.spacing_m[r] * e[vol.axes[r]] for r in range(3)
    )
    np.testing.assert_allclose(vol.to_m(idx), expected, rtol=0, atol=1e-15)
    np.testing.assert_allclose(vol.to_index(vol.to_m(idx)), idx, rtol=0, atol=1e-9)


def _write_npz(path, **arrays):
    np.savez_compressed(path, **arrays)
    return path


def _good_arrays():
    return dict(
        volume=np.zeros((2, 3, 4), np.uint8),
        spacing_m=np.array([25e-6, 25e-6, 5e-6]),
        origin_m=np.zeros(3),
        axes=np.array([1, 0, 2], np.int64),
    )


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(spacing_m=None), "missing key 'spacing_m'"),
        (dict(volume=np.array([[1, 2]], dtype=object)), "key 'volume' holds pickled Python objects"),
        (dict(volume=np.zeros((2, 3, 4), np.float64)), "key 'volume' has dtype float64, expected uint8"),
        (dict(volume=np.zeros((2, 3), np.uint8)), "volume has shape (2, 3), expected (n_b, n_a, n_z)"),
        (dict(spacing_m=np.array([1e-5, 1e-5])), "spacing_m has shape (2,), expected (3,)"),
        (dict(spacing_m=np.array([1e-5, np.nan, 1e-5])), "spacing_m is not finite"),
        (dict(spacing_m=np.array([1e-5, 0.0, 1e-5])), "spacing_m must be positive"),
        (dict(origin_m=np.array([0, 0, np.inf])), "origin_m is not finite"),
        (dict(axes=np.array([0, 0, 2])), "axes must be a permutation of (0, 1, 2)"),
        (dict(axes=np.array([0.0, 1.0, 2.0])), "key 'axes' has dtype float64, expected int64"),
    ],
)
def test_malformed_file_is_a_one_line_volume_error(tmp_path, change, message):
    arrays = _good_arrays()
    for k, v in change.items():
        if v is None:
            del arrays[k]
        else:
            arrays[k] = v
    path = _write_npz(tmp_path / "bad.npz", **arrays)  # savez pickles object arrays
    with pytest.raises(VolumeError) as info:
        load_volume(path)
    text = str(info.value)
    assert message in text and str(path) in text and "\n" not in text
    assert isinstance(info.value, CalibError)


def test_not_an_npz_is_a_volume_error(tmp_path):
    text_file = tmp_path / "scan.npz"
    text_file.write_text("B-scan,A-line\n1,2\n")
    with pytest.raises(VolumeError, match="not an npz archive"):
        load_volume(text_file)
    npy = tmp_path / "scan.npy"
    np.save(npy, np.zeros((2, 2, 2), np.uint8))
    with pytest.raises(VolumeError, match="not an npz archive"):
        load_volume(npy)
    with pytest.raises(VolumeError, match="no such file"):
        load_volume(tmp_path / "missing.npz")


def test_corrupt_npz_is_a_volume_error(tmp_path):
    arrays = _good_arrays()
    broken = tmp_path / "broken.npz"
    with zipfile.ZipFile(broken, "w") as z:
        for k in ("spacing_m", "origin_m", "axes"):
            with z.open(f"{k}.npy", "w") as fh:
                np.lib.format.write_array(fh, arrays[k])
        z.writestr("volume.npy", b"\x93NUMPY garbage")
    with pytest.raises(VolumeError, match="key 'volume'"):
        load_volume(broken)


def test_constructor_validates_too(rng):
    with pytest.raises(VolumeError, match="expected uint8"):
        OCTVolume(np.zeros((2, 2, 2), np.int16), SPACING, np.zeros(3))
    with pytest.raises(VolumeError, match="permutation"):
        OCTVolume(np.zeros((2, 2, 2), np.uint8), SPACING, np.zeros(3), (0, 1, 1))


# ---------------------------------------------------------------- step 1a: surface


def test_surface_recovers_a_tilted_plane_and_drops_specks(rng):
    # A plane z = z0 + 0.2 x with a Gaussian axial return; a 2x2-sample speck above it.
    n_b, n_a, n_z = 40, 60, 300
    spacing = np.array([25e-6, 25e-6, 5e-6])
    j = np.arange(n_a)
    kz = 80.3 + 0.2 * j * spacing[1] / spacing[2]  # fractional depth per A-line
    k = np.arange(n_z)
    profile = 170 * np.exp(-0.5 * (k[None, :] - kz[:, None]) ** 2)
    vol = np.clip(rng.normal(30, 8, (n_b, n_a, n_z)) + profile[None], 0, 255)
    vol[10, 20:22, 30:32] = 250  # bright speck 50 samples above the plane
    vol = OCTVolume(np.round(vol).astype(np.uint8), spacing, np.zeros(3))
    cloud = extract_surface(vol)
    assert cloud.n_points == n_b * n_a  # every A-line, speck A-lines included
    assert cloud.n_removed_components >= 1
    depth = cloud.index[:, 2].reshape(n_b, n_a)
    # Parabolic peak interpolation of a sigma-1 return at SNR ~20: 0.057 sample rms
    # (3 seeds), largest of 2400 at ~3.5 rms. Limits: 0.1 rms and 0.35 (6 rms) each;
    # the speck, if kept, would be 50 samples off.
    np.testing.assert_allclose(depth, np.broadcast_to(kz, (n_b, n_a)), atol=0.35)
    assert np.sqrt(np.mean((depth - kz) ** 2)) < 0.1


def test_surface_finds_the_peak_of_a_broad_return(rng):
    # A steep surface spreads its return in depth (slope x pitch): here a sigma of 5
    # samples (25 um), which crosses the threshold ~12 samples before its peak.
    n_b, n_a, n_z = 8, 50, 300
    k = np.arange(n_z)
    kz = 120.0 + 0.37 * np.arange(n_a)
    profile = 170 * np.exp(-0.5 * ((k[None, :] - kz[:, None]) / 5.0) ** 2)
    vol = np.clip(rng.normal(30, 8, (n_b, n_a, n_z)) + profile[None], 0, 255).astype(np.uint8)
    cloud = extract_surface(OCTVolume(vol, SPACING, np.zeros(3)))
    assert cloud.n_points == n_b * n_a
    # A broad peak is flat: 8 gray levels of noise move its vertex by ~0.4 sample rms.
    np.testing.assert_allclose(cloud.index[:, 2].reshape(n_b, n_a), np.broadcast_to(kz, (n_b, n_a)), atol=2.0)


def test_surface_threshold_ignores_a_surface_filling_the_field(rng):
    # A plane under every A-line puts ~2 % of the samples on the surface, more than the
    # 1 % above the noise quantile: the noise floor must leave the returns out.
    n_b, n_a, n_z = 16, 64, 300
    k = np.arange(n_z)
    profile = 170 * np.exp(-0.5 * (k[None, :] - (100 + 0.5 * np.arange(n_a))[:, None]) ** 2)
    vol = np.clip(rng.normal(30, 8, (n_b, n_a, n_z)) + profile[None], 0, 255).astype(np.uint8)
    cloud = extract_surface(OCTVolume(vol, SPACING, np.zeros(3)))
    # Blurred normal noise (sigma ~4): median 30, q99 - median ~10, threshold ~60;
    # the returns in the quantile would lift it above 100.
    assert abs(cloud.noise_median - 30) < 2 and cloud.threshold < 90
    assert cloud.n_points == n_b * n_a


def test_surface_of_noise_is_empty(rng):
    vol = OCTVolume(np.clip(rng.normal(40, 10, (32, 64, 256)), 0, 255).astype(np.uint8), SPACING, np.zeros(3))
    assert extract_surface(vol).n_points == 0


# ---------------------------------------------------------------- step 1b: bounding box


def test_peak_bounds_of_a_uniform_distribution():
    x = np.linspace(-1e-3, 2e-3, 30001)
    lo, hi = peak_bounds(x, 10e-6, 50e-6, 0.02)
    # The moving average (5 bins) spreads each edge over +-25 um; 2 % of the plateau is
    # crossed within half a bin of the edge.
    assert abs(lo + 1e-3) < 25e-6 and abs(hi - 2e-3) < 25e-6


def test_bounding_box_rejects_outliers_and_keeps_the_tool(rng):
    axis = unit_axis(30, 67)
    end = np.array([2.5e-3, 2.0e-3, 2.0e-3])
    P = surface_cloud(end, axis, 20e-6, (0, 3e-3), (0, 3e-3), "round", 5e-6, rng)
    n = len(P)
    # 3 % outliers 0.2-1.5 mm off the shaft surface (stray reflections, debris): the
    # far side of the box along each principal direction.
    c = P.mean(axis=0)
    V = np.linalg.svd(P - c, full_matrices=False)[2]
    ext = np.abs((P - c) @ V.T).max(axis=0)
    m = int(0.03 * n)
    k = rng.integers(0, 3, m)
    sign = rng.choice([-1.0, 1.0], m)
    coords = rng.uniform(-1, 1, (m, 3)) * ext * 0.9
    coords[np.arange(m), k] = sign * (ext[k] + rng.uniform(0.2e-3, 1.5e-3, m))
    outliers = c + coords @ V
    box = bounding_box(np.vstack([P, outliers]))
    assert not box.inliers[n:].any()
    # The 2 % level cuts only the sparse tails (steep shaft sides, the tip): the
    # kept share is bounded by how few points live there, < 1 %.
    assert box.inliers[:n].mean() > 0.99
    # PCA of a half-shaft cut obliquely by the field border is biased (here ~1 deg);
    # it only has to start the cylinder fit, which is tested from 2 deg off.
    assert angle_deg(box.axis_guess, axis) < 2.0
    assert box.axis_guess @ axis > 0  # towards the sparser, rounded end


def test_bounding_box_needs_points():
    with pytest.raises(LocalizationError, match="at least 4 points"):
        bounding_box(np.zeros((3, 3)))


# ---------------------------------------------------------------- step 2: split


def test_split_at_the_stated_distance(rng):
    axis = unit_axis(-40, 70)
    s = rng.uniform(-3e-3, 0.0, 2000)
    P = np.array([1e-3, 2e-3, 3e-3]) + np.outer(s, axis) + rng.normal(0, 0.2e-3, (2000, 3))
    sp = split_shaft(P, 2 * axis, 0.5e-3)  # the axis need not be unit
    proj = P @ axis
    np.testing.assert_array_equal(sp.shaft, proj < proj.max() - 0.5e-3)
    assert sp.outermost == proj.argmax()
    assert np.isclose((P[sp.outermost] - sp.plane_point_m) @ axis, 0.5e-3, rtol=0, atol=1e-15)
    assert 0 < sp.tip.sum() < 2000 and (sp.tip == ~sp.shaft).all()
    with pytest.raises(LocalizationError):
        split_shaft(P, np.zeros(3))


# ---------------------------------------------------------------- step 3: cylinder


def _upper_shaft(rng, noise_m=5e-6, arc_deg=None):
    axis = unit_axis(30, 67)
    end = np.array([4e-3, 3e-3, 2e-3])  # the tip lies outside the 3 x 3 mm grid
    P = surface_cloud(end, axis, 20e-6, (0, 3e-3), (0, 3e-3), "flat", noise_m, rng)
    if arc_deg is not None:  # only the top +-arc_deg of the shaft returns light
        w = P - end
        radial = w - np.outer(w @ axis, axis)
        up = -EZ + axis[2] * axis
        up /= np.linalg.norm(up)
        P = P[radial @ up > np.cos(np.deg2rad(arc_deg)) * np.linalg.norm(radial, axis=1)]
    return P, axis, end


def test_cylinder_fit_recovers_a_noisy_upper_half_shaft(rng):
    P, axis, end = _upper_shaft(rng)
    # Start from a guess 2 deg off, as PCA of a half-shaft can be.
    guess = axis + np.tan(np.deg2rad(2)) * np.cross(axis, EZ) / np.linalg.norm(np.cross(axis, EZ))
    fit = fit_cylinder(P, guess)
    # ~7800 points over L ~ 3.3 mm with 5 um noise: the axis angle has sigma
    # noise / (L sqrt(N/12)) ~ 0.0035 deg per component (30 seeds: max 0.008 deg);
    # the radius sigma is 0.1 um (30 seeds). Limits at about 5 sigma.
    assert angle_deg(fit.axis, axis) < 0.02
    assert fit.axis @ guess > 0
    assert abs(fit.radius_m - R) < 0.5e-6
    assert distance_to_line(fit.point_m, end, axis) < 1e-6
    assert 2e-6 < fit.rms_m < 5e-6  # the 5 um depth noise, projected on the normals
    assert fit.success and fit.n_points == len(P)


def test_cylinder_fit_leaves_out_points_inside_the_shaft_off_to_one_side(rng):
    """The recess of a side port seen obliquely (the audit of 2026-12-25): ~30 points 20-100 um
    inside the surface, off the top line by 40 deg, near the tip end. Under the robust loss alone
    each still pulled with ~f_scale and tilted the axis (6-14 mdeg rendered); rejected, they do not."""
    P, axis, end = _upper_shaft(rng)
    w = P - end
    t = w @ axis
    radial = w - np.outer(t, axis)
    side = np.cross(axis, -EZ)
    side /= np.linalg.norm(side)
    up = -EZ + axis[2] * axis
    up /= np.linalg.norm(up)
    ang = np.degrees(np.arctan2(radial @ side, radial @ up))
    near = np.flatnonzero((t > t.max() - 0.6e-3) & (np.abs(ang - 40) < 12))[:30]
    assert len(near) >= 20
    clean = fit_cylinder(P, axis)  # the same noise without the recess: what the fit should give
    assert clean.n_rejected < 5  # 5 um gaussian noise: next to nothing rejected
    P = P.copy()
    P[near] -= radial[near] / np.linalg.norm(radial[near], axis=1)[:, None] * rng.uniform(20e-6, 100e-6, (len(near), 1))
    biased = fit_cylinder(P, axis, CylinderOptions(reject_sigmas=None))
    fit = fit_cylinder(P, axis)
    # 8 seeds: 6.3-7.8 mdeg from the clean fit under the robust loss alone, 0.03-0.8 mdeg rejected
    # (30 fewer noisy points); 29-32 points rejected
    assert angle_deg(biased.axis, clean.axis) > 0.004
    assert angle_deg(fit.axis, clean.axis) < 0.002
    assert len(near) - 3 <= fit.n_rejected < len(near) + 10
    assert fit.rms_m > biased.rms_m * 0.9  # the rms still counts every point


def test_cylinder_fit_on_a_narrow_arc_and_with_known_radius(rng):
    P, axis, end = _upper_shaft(rng, arc_deg=45)
    fit = fit_cylinder(P, P[-1] - P[0])  # a crude guess: a chord of the cloud
    # +-45 deg of arc couples radius and depth of the axis: 30 seeds give an axis
    # error up to 0.02 deg and a radius sigma of 0.8 um; limits at ~4-5 sigma.
    assert angle_deg(fit.axis, axis) < 0.05
    assert abs(fit.radius_m - R) < 4e-6
    fixed = fit_cylinder(P, P[-1] - P[0], CylinderOptions(radius_m=R))
    assert fixed.radius_m == R
    assert distance_to_line(fixed.point_m, end, axis) < 1e-6
    assert angle_deg(fixed.axis, axis) < 0.05


@pytest.mark.parametrize("fixed_radius", [False, True])
def test_cylinder_jacobian_matches_finite_differences(rng, fixed_radius):
    from calib.oct.cylinder import CylinderFrame, jacobian, residuals

    frame = CylinderFrame.around(unit_axis(30, 67), fixed_radius)
    X = rng.normal(0, 1, (50, 3))
    x = rng.normal(0, 0.2, 4 if fixed_radius else 5)
    h = 1e-6
    J_fd = np.column_stack(
        [(residuals(x + h * e, X, frame) - residuals(x - h * e, X, frame)) / (2 * h) for e in np.eye(x.size)]
    )
    # Central differences of smooth O(1) residuals: truncation ~h^2 = 1e-12, rounding
    # ~1e-16 / h = 1e-10.
    np.testing.assert_allclose(jacobian(x, X, frame), J_fd, rtol=0, atol=1e-8)


def test_cylinder_fit_rejects_degenerate_input():
    with pytest.raises(LocalizationError, match="at least 6 points"):
        fit_cylinder(np.zeros((5, 3)), EZ)


# ---------------------------------------------------------------- step 4: tip


def test_cumulative_percentage_counts_strictly_smaller_d():
    P = np.array([[0.0, 0, 0], [1.0, 0, 0], [1.0, 5, 0], [3.0, 0, 0]])
    d, pct, outermost = cumulative_percentage(P, np.array([1.0, 0, 0]))
    np.testing.assert_array_equal(d, [-3.0, -2.0, -2.0, 0.0])
    np.testing.assert_array_equal(pct, [0.0, 25.0, 25.0, 75.0])
    assert outermost == 3


def _grid_tip_cloud(end_kind, axis, noise_m=0.0, rng=None, grid_m=5e-6):
    """Horizontal-ish shaft whose extreme point along the axis sits on a grid node."""
    apex = np.array([0.0, 0.0, 1e-3])
    end = apex - (R * axis if end_kind == "round" else 0.0)
    P = surface_cloud(end, axis, grid_m, (-3e-3, 0.6e-3), (-1.5e-3, 1.5e-3), end_kind, noise_m, rng, 3.5e-3)
    return P, apex


def test_tip_of_a_blunt_end_is_the_end_face(rng):
    axis = unit_axis(20, 80)  # tip 10 deg below horizontal: the end face is hidden
    P, apex = _grid_tip_cloud("flat", axis, 3e-6, rng, 10e-6)
    tip = estimate_tip(P, axis, apex)
    # The visible surface ends on the face plane; along the axis the last points fall
    # within a fraction of the 10 um grid of it, and the line through ~1500 window
    # points averages that: < 2 um.
    assert abs((tip.tip_m - apex) @ axis) < 2e-6
    assert distance_to_line(tip.tip_m, apex, axis) < 1e-9  # on the axis by construction
    assert tip.d_tip_m <= 2e-6 and tip.n_rejected == 0


def test_tip_of_a_rounded_end_is_the_effective_end():
    # Seen from the side (axis horizontal), a hemispherical end of radius r shows the
    # footprint w(t) = 2 sqrt(r^2 - (r - t)^2) at depth t behind the apex. With d = -t,
    # 100 - percentage = c A(t), A = integral of w, so the thesis' line through the
    # window points (density w) reaches 100 % at d_tip = p / q, where p + q t is the
    # w-weighted least-squares line of A(t) on [0, 0.15 mm]. Computed here by
    # quadrature, independently of the code under test.
    axis = unit_axis(20, 90)
    P, apex = _grid_tip_cloud("round", axis)
    T = 0.15e-3
    t = np.linspace(0, T, 200001)
    w = 2 * np.sqrt(np.maximum(R**2 - (R - t) ** 2, 0))
    A = np.concatenate([[0], np.cumsum((w[1:] + w[:-1]) / 2 * np.diff(t))])
    q, p = np.polyfit(t, A, 1, w=np.sqrt(w))
    predicted = p / q  # -20.3 um for r = 0.45 mm
    tip = estimate_tip(P, axis, apex)
    # The grid (5 um) discretizes the footprint; its area error moves d_tip < 1 um.
    assert abs(tip.d_tip_m - predicted) < 1e-6
    assert abs((tip.tip_m - apex) @ axis - predicted) < 1e-6
    # A 3-RMS clip would trim the curved end round after round (see TipOptions).
    trimmed = estimate_tip(P, axis, apex, TipOptions(clip_sigma=3.0))
    assert trimmed.n_rejected > 100 and abs(trimmed.d_tip_m - predicted) > 3e-6


def test_tip_rejects_stray_points_beyond_the_end(rng):
    axis = unit_axis(20, 80)
    P, apex = _grid_tip_cloud("flat", axis, 3e-6, rng, 10e-6)
    strays = apex + np.outer([30e-6, 45e-6, 60e-6], axis)
    tip = estimate_tip(np.vstack([P, strays]), axis, apex)
    assert tip.n_rejected >= 3
    assert abs(tip.d_tip_m + 60e-6) < 2e-6  # d = 0 is now the farthest stray
    assert abs((tip.tip_m - apex) @ axis) < 2e-6


def test_tip_needs_points_in_the_window():
    P = np.array([[0.0, 0, 0], [-1e-3, 0, 0], [-2e-3, 0, 0], [-3e-3, 0, 0], [-4e-3, 0, 0], [-5e-3, 0, 0]])
    with pytest.raises(LocalizationError, match="at least 5 points within 0.15 mm"):
        estimate_tip(P, np.array([1.0, 0, 0]), np.zeros(3))


# ---------------------------------------------------------------- the pipeline


@pytest.mark.parametrize("azimuth", [30.0, 160.0, -110.0])
def test_localize_recovers_tip_and_axis_of_a_rendered_tool(rng, azimuth):
    # The tool meets the lens axis at 67 deg (scenes/iriss), tip pointing into the
    # sample, entering the 3.2 mm field from the side given by the azimuth.
    axis = unit_axis(azimuth, 67)
    tip_true = np.array([1.6e-3, 1.6e-3, 2.2e-3]) + 0.5e-3 * np.array([axis[0], axis[1], 0.0])
    vol = render_volume(SHAPE, SPACING, tip_true, axis, "flat", rng=rng)
    loc = localize(vol)
    assert loc.detected and not loc.poor, loc.reason
    # Noise 8 gray levels on a 170 return: sub-micrometre depth noise per point and
    # > 2500 shaft points put the axis within 0.002 deg (8 seeds x 4 azimuths). The
    # 25 um lateral grid quantizes where the end is seen: over grid phases the tip
    # moves +-2.5 um along the axis (0.2 um across), noise or not. Limits: 0.01 deg,
    # under a third of the thesis' 0.035 deg precision; 5 um, a third of its 15 um.
    assert angle_deg(loc.axis_m, axis) < 0.01
    assert np.linalg.norm(loc.tip_m - tip_true) < 5e-6
    assert abs(loc.radius_m - R) < 1e-6 and loc.rms_m < 5e-6
    assert loc.n_surface >= loc.n_inliers >= loc.n_shaft > 1000
    json.dumps(loc.to_dict())


def test_localize_orients_a_steep_tool_leaving_through_the_top(rng):
    # 50 deg from the lens axis the shaft rises out of the 2.56 mm depth range before it
    # reaches the lateral border: the top face of the box is where it enters.
    axis = unit_axis(30, 50)
    tip_true = np.array([2.0e-3, 1.8e-3, 1.5e-3])
    loc = localize(render_volume(SHAPE, SPACING, tip_true, axis, "flat", rng=rng))
    assert loc.detected and not loc.poor, loc.reason
    # ~1500 shaft points over ~1.3 mm (half the count, half the length of the test
    # above): a few times its axis error, 0.005-0.010 deg over seeds; limit 0.02 deg.
    assert loc.axis_m @ axis > 0 and angle_deg(loc.axis_m, axis) < 0.02
    assert np.linalg.norm(loc.tip_m - tip_true) < 5e-6  # grid phase, as above


def test_localize_rounded_tool_puts_the_tip_on_the_axis_inside_the_apex(rng):
    axis = unit_axis(30, 67)
    center = np.array([2.0e-3, 1.8e-3, 1.5e-3])
    vol = render_volume(SHAPE, SPACING, center, axis, "round", rng=rng)
    loc = localize(vol)
    assert loc.detected and not loc.poor, loc.reason
    apex = center + R * axis
    err = loc.tip_m - apex
    assert distance_to_line(loc.tip_m, apex, axis) < 3e-6
    # Pointing 23 deg into the sample hides the apex: the outermost visible point is
    # at r sin(67 deg) = 414 um from the centre (less on a 25 um grid), and d_tip lies
    # behind it (tip.py). So the tip is inside the apex, by less than r.
    assert -R < err @ axis < -(R - R * np.sin(np.deg2rad(67)))


def test_empty_volume_is_not_detected():
    for value in (0, 50):
        vol = OCTVolume(np.full(SHAPE, value, np.uint8), SPACING, np.zeros(3))
        loc = localize(vol)
        assert not loc.detected and loc.reason.startswith("empty volume")
        assert np.isnan(loc.tip_m).all() and np.isnan(loc.axis_m).all()
    zero = localize(OCTVolume(np.zeros((0, 4, 4), np.uint8), SPACING, np.zeros(3)))
    assert not zero.detected and zero.reason.startswith("empty volume")


@pytest.mark.parametrize("kind", ["normal", "uniform"])
def test_noise_volume_is_not_detected(rng, kind):
    if kind == "normal":
        v = np.clip(rng.normal(40, 10, SHAPE), 0, 255)
    else:
        v = rng.uniform(0, 256, SHAPE)
    loc = localize(OCTVolume(v.astype(np.uint8), SPACING, np.zeros(3)))
    assert not loc.detected
    assert loc.reason.startswith(("no tool", "sparse cloud")), loc.reason


def test_a_flat_sample_surface_is_not_a_tool(rng):
    # A plane across the whole field: plenty of points, but no shaft to fit.
    n_b, n_a, n_z = SHAPE
    kz = 200 + 0.1 * np.arange(n_a)
    profile = 170 * np.exp(-0.5 * (np.arange(n_z)[None, :] - kz[:, None]) ** 2)
    v = np.clip(rng.normal(30, 8, SHAPE) + profile[None], 0, 255).astype(np.uint8)
    loc = localize(OCTVolume(v, SPACING, np.zeros(3)))
    assert not loc.detected and loc.reason.startswith("no tool"), loc.reason


def test_a_tool_crossing_the_scan_is_poor(rng):
    axis = unit_axis(0, 80)
    vol = render_volume(SHAPE, SPACING, np.array([6e-3, 1.6e-3, 1.5e-3]), axis, rng=rng)
    loc = localize(vol)
    assert loc.detected and loc.poor and "tip at the scan border" in loc.reason


def test_a_glimpse_of_a_tool_is_a_sparse_cloud(rng):
    axis = unit_axis(45, 67)
    vol = render_volume(SHAPE, SPACING, np.array([0.05e-3, 0.05e-3, 1.5e-3]), axis, rng=rng)
    loc = localize(vol)
    assert not loc.detected and loc.reason.startswith("sparse cloud"), loc.reason
    assert 0 < loc.n_surface < LocalizationOptions().min_points


def test_too_few_shaft_points_is_not_detected(rng):
    # The tip 0.8 mm into the field: ~0.4 mm of shaft behind the 0.5 mm split.
    axis = unit_axis(0, 67)
    vol = render_volume(SHAPE, SPACING, np.array([0.8e-3, 1.6e-3, 1.5e-3]), axis, rng=rng)
    loc = localize(vol, LocalizationOptions(min_shaft_points=1000))
    assert not loc.detected and loc.reason.startswith("too few shaft points"), loc.reason
    assert 0 < loc.n_shaft < 1000


def test_options_reach_the_steps(rng):
    axis = unit_axis(30, 67)
    vol = render_volume(SHAPE, SPACING, np.array([2.0e-3, 1.8e-3, 1.5e-3]), axis, rng=rng)
    loose = localize(vol, LocalizationOptions(box=BoxOptions(peak_fraction=0.0)))
    fixed = localize(vol, LocalizationOptions(cylinder=CylinderOptions(radius_m=R)))
    assert loose.detected and fixed.detected and fixed.radius_m == R
    assert localize(vol, LocalizationOptions(max_rms_m=1e-9)).poor


def test_localize_each_gives_what_localize_gives_with_each_tip_model(rng, monkeypatch):
    """One pass of the shared steps for several tip models (the precision test compares
    both): each result equals localize's with that model, field by field, and a model's
    own failure leaves the others detected."""
    pipeline = importlib.import_module("calib.oct.localize")  # the module: calib.oct.localize is the function

    axis = unit_axis(30, 67)
    vol = render_volume(SHAPE, SPACING, np.array([2.0e-3, 1.8e-3, 1.5e-3]), axis, "round", rng=rng)
    models = ("thesis", "hemisphere")
    both = localize_each(vol, LocalizationOptions(), models)
    thesis = both["thesis"]
    assert list(both) == list(models)
    for model in models:
        alone = localize(vol, LocalizationOptions(tip_model=model))
        assert alone.detected and json.dumps(both[model].to_dict()) == json.dumps(alone.to_dict())
    assert np.linalg.norm(both["thesis"].tip_m - both["hemisphere"].tip_m) > 1e-5  # the models differ here

    def no_cap(*args, **kwargs):
        raise LocalizationError("hemisphere tip: 3 cap points (< 20)")

    monkeypatch.setattr(pipeline, "hemisphere_tip", no_cap)
    both = localize_each(vol, LocalizationOptions(), models)
    assert json.dumps(both["thesis"].to_dict()) == json.dumps(thesis.to_dict())
    assert not both["hemisphere"].detected and both["hemisphere"].reason.startswith("hemisphere tip")
    with pytest.raises(LocalizationError, match="unknown tip model 'sphere'"):
        localize_each(vol, LocalizationOptions(), ("sphere",))


@pytest.mark.parametrize("polar", [67.0, 80.0, 100.0, 113.0, 135.0])
def test_a_tip_model_that_misses_the_end_is_flagged_poor(rng, polar):
    # A flat end and a hemispherical one, seen from behind (67, 80 deg), from the side
    # and head-on (100-135 deg: the face towards the lens). Each tip model is unbiased on
    # one of them and flagged poor where its error is large; never flagged on its own end.
    axis = unit_axis(30, polar)
    apex = np.array([1.6e-3, 1.6e-3, 1.2e-3]) + 0.5e-3 * np.array([axis[0], axis[1], 0.0])
    models = ("thesis", "hemisphere")
    for end in ("flat", "round"):
        vol = render_volume(SHAPE, SPACING, apex - (R * axis if end == "round" else 0.0), axis, end, rng=rng)
        locs = localize_each(vol, LocalizationOptions(), models)
        for model, loc in locs.items():
            assert loc.detected, loc.reason
            error = np.linalg.norm(loc.tip_m - apex)
            if loc.poor:
                assert "beyond the outermost point" in loc.reason or "not the assumed rounded shape" in loc.reason
            if (end, model) == ("round", "hemisphere"):
                assert not loc.poor and error < 2e-6, loc.reason
            elif (end, model) == ("flat", "hemisphere"):
                # The cap fit makes a hemisphere of the last 0.1 mm of shaft (from behind,
                # ~370 um off) or of the face (~150 um): flagged every time.
                assert loc.poor and error > 100e-6, loc.reason
            elif end == "flat":  # the thesis' step 4 on a blunt end: exact unless the face is seen
                # Seen head-on, the face's points share one d and lift the percentage
                # line: the tip lands beyond the end by ~d_tip (16-84 um here).
                assert loc.poor == (error > 10e-6), (error, loc.reason)
                assert abs(error - max(loc.d_tip_m, 0.0)) < 2e-6
            else:  # the thesis' step 4 on a rounded end: behind the apex (the known view bias), not beyond
                assert not loc.poor and loc.d_tip_m < 10e-6, loc.reason


@pytest.mark.parametrize("polar, steep", [(15.0, True), (20.0, True), (22.0, True), (25.0, False), (35.0, False)])
def test_a_view_that_hides_the_end_is_flagged_for_the_hemisphere_model(polar, steep):
    # Within ~22 deg of the lens axis the view shows < 5 % of the end's length (grazing 20 deg,
    # calib.oct.cap.hidden_length): the apex is extrapolated from the shaft's last points,
    # 7-31 um off here and unflagged before; at 25 deg it is 2 um off.
    rng = np.random.default_rng(0)
    axis = unit_axis(30, polar)
    apex = np.array([1.6e-3, 1.6e-3, 3.5e-3])
    vol = render_volume((128, 128, 1024), SPACING, apex - R * axis, axis, "round", rng=rng)
    loc = localize_each(vol, LocalizationOptions(), ("hemisphere",))["hemisphere"]
    assert loc.detected
    error = np.linalg.norm(loc.tip_m - apex)
    assert loc.poor == steep and ("steep view" in loc.reason) == steep, loc.reason
    assert (error > 5e-6) if steep else (error < 3e-6), error


def test_a_volume_whose_third_index_is_not_depth_is_refused_by_localize(tmp_path, rng, capsys):
    """Any permutation of axes is a valid file, but the steps read index 2 as the A-line along
    the lens axis: a depth-first volume was localized ~70 um off and only flagged POOR (the
    OCT audit). It is one line, exit 2, now."""
    from fkcal.cli import main

    path = tmp_path / "scan.npz"
    save_volume(path, _random_volume(rng, (2, 0, 1)))
    assert load_volume(path).axes.tolist() == [2, 0, 1]  # the file is valid
    with pytest.raises(LocalizationError, match=r"axes\[2\] must be 2"):
        localize(load_volume(path))
    assert main(["localize", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "axes [2, 0, 1]" in err[0]


def test_a_volume_of_another_dtype_is_refused_before_its_data_is_read(tmp_path):
    """The dtype comes from the .npy header: a float64 volume took 622 MB to refuse (the OCT audit)."""
    import tracemalloc

    arrays = _good_arrays()
    arrays["volume"] = np.zeros((64, 64, 512), np.float64)  # 16 MB
    path = _write_npz(tmp_path / "f64.npz", **arrays)
    tracemalloc.start()
    try:
        with pytest.raises(VolumeError, match="key 'volume' has dtype float64, expected uint8"):
            load_volume(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 4e6  # far below the 16 MB array
