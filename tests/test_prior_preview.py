"""build-prior's preview.png: its size and bytes, and the plane sections it draws (a mug's handle is a loop of its
own, a holey lid an open polyline)."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from PIL import Image

from ivfc_tools.prior import preview

from helpers import prior_meshes


@pytest.fixture(scope="module")
def mugs():
    """Closed voxel mugs with and without the handle: {True: mesh, False: mesh}."""
    return {handle: prior_meshes.voxel_mug(handle) for handle in (True, False)}


def test_torus_sections_are_its_two_circles():
    """A torus (R 0.3, r 0.1) cut by its equatorial plane: two closed circles of radii 0.4 and 0.2; cut through its
    axis: two closed circles of radius 0.1 centred at +-0.3."""
    torus = trimesh.creation.torus(0.3, 0.1, major_sections=128, minor_sections=64)
    eq = preview.section_loops(torus, axis=2)
    assert [lp.closed for lp in eq] == [True, True]
    radii = [np.linalg.norm(lp.points[:, :2], axis=1) for lp in eq]
    np.testing.assert_allclose(radii[0], 0.4, atol=1e-3)
    np.testing.assert_allclose(radii[1], 0.2, atol=2e-3)
    assert np.abs(eq[0].points[:, 2]).max() < 1e-12
    side = preview.section_loops(torus, axis=1)
    assert [lp.closed for lp in side] == [True, True]
    centres = sorted(float(lp.points[:, 0].mean()) for lp in side)
    np.testing.assert_allclose(centres, [-0.3, 0.3], atol=2e-3)
    for lp in side:
        np.testing.assert_allclose(np.hypot(np.abs(lp.points[:, 0]) - 0.3, lp.points[:, 2]), 0.1, atol=1e-3)


def test_mug_sections_show_the_handle_as_its_own_loop(mugs):
    """y = 0 (mid-height): outer and inner wall, plus the handle's far tube (x 0.435-0.485) as a separate closed
    loop; z = 0 (the handle's plane): the cup's outline and the handle's hole (x 0.255-0.435, |y| <= 0.095).
    Without the handle neither extra loop is there."""
    def extra(mesh, axis):
        return [lp for lp in preview.section_loops(mesh, axis) if lp.closed and lp.points[:, 0].min() > 0.25]

    mid = preview.section_loops(mugs[True], 1)
    assert [lp.closed for lp in mid] == [True, True, True]
    (tube,) = extra(mugs[True], 1)
    np.testing.assert_allclose([tube.points[:, 0].min(), tube.points[:, 0].max()], [0.435, 0.485], atol=1e-9)
    plane = preview.section_loops(mugs[True], 2)
    assert [lp.closed for lp in plane] == [True, True]
    (hole,) = extra(mugs[True], 2)
    lo, hi = hole.points.min(0), hole.points.max(0)
    np.testing.assert_allclose([lo[0], hi[0], lo[1], hi[1]], [0.255, 0.435, -0.095, 0.095], atol=1e-9)
    assert np.abs(hole.points[:, 2]).max() < 1e-12  # on the plane
    assert extra(mugs[False], 1) == [] and extra(mugs[False], 2) == []
    assert len(preview.section_loops(mugs[False], 1)) == 2 and len(preview.section_loops(mugs[False], 2)) == 1
    for m in mugs.values():  # x = 0 misses the handle: the cup's U outline only
        assert [lp.closed for lp in preview.section_loops(m, 0)] == [True]


def test_can_with_a_hole_in_its_lid_has_an_open_section():
    """A closed can (r 0.3, h 0.6): each NOCS-plane section is one closed loop. With a hole of radius 0.12 cut in the
    top lid, the x = 0 and z = 0 sections become one open polyline ending at the hole's rim; y = 0 stays closed."""
    can = prior_meshes.y_up(trimesh.creation.cylinder(radius=0.3, height=0.6, sections=96)).subdivide_to_size(0.02)
    for axis in range(3):
        assert [lp.closed for lp in preview.section_loops(can, axis)] == [True]
    holey = prior_meshes.keep(can, lambda c: ~((c[:, 1] > 0.29) & (np.hypot(c[:, 0], c[:, 2]) < 0.12)))
    assert [lp.closed for lp in preview.section_loops(holey, 1)] == [True]
    for axis, along in ((0, 2), (2, 0)):
        (lp,) = preview.section_loops(holey, axis)
        assert not lp.closed
        ends = lp.points[[0, -1]]
        np.testing.assert_allclose(ends[:, 1], 0.3, atol=1e-9)
        np.testing.assert_allclose(np.sort(ends[:, along]), [-0.12, 0.12], atol=0.02)


@pytest.mark.slow
def test_preview_png_size_and_same_bytes(mugs, tmp_path):
    pts = trimesh.sample.sample_surface(mugs[True], 1024, seed=1)[0]
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    preview.save_preview(a, mugs[True], pts, title="mug: test")
    preview.save_preview(b, mugs[True], pts, title="mug: test")
    assert a.read_bytes() == b.read_bytes()
    with Image.open(a) as im:
        assert im.size == preview.SIZE == (1280, 680)
        px = np.asarray(im.convert("RGB"))
    # the shaded front view fills its panel: object pixels span >= 250 px in both directions
    panel = px[60:340, :320]
    ys, xs = np.nonzero((np.abs(panel.astype(int) - 255).sum(-1) > 30))
    assert xs.max() - xs.min() >= 250 and ys.max() - ys.min() >= 250
