"""World versions: every template fills its box, world 2's and world 3's cues sit where real ones do, and world 3
changes appearance only (the same boxes, motion and random draws as world 2)."""
import numpy as np
import pytest

from pipelines.core.config import SynthConfig, stored_config
from pipelines.core.contract import StageError
from pipelines.synth.shapes import (
    CHAMFERS,
    CUES,
    CUES3,
    TEMPLATES,
    WORLDS,
    chamfer_planes,
    rider_parts,
    template_parts,
)
from pipelines.synth.world import build_world

UNNORMALISED = ("lamp_post", "tree", "bicycle_rack", "rider")


@pytest.mark.parametrize("world", WORLDS)
def test_templates_of_every_world_fill_their_box_exactly(world):
    """Object parts make the annotation box tight: their union is exactly the unit box (riders included)."""
    parts = {name: template_parts(name, world) for name in TEMPLATES}
    parts.update({f"{c}+rider": rider_parts(c, world) for c in ("bicycle", "motorcycle")})
    cues = {1: {}, 2: CUES, 3: CUES3}[world]
    for name, p in parts.items():
        assert np.all(p.lo <= p.hi) and len(p.slots) == len(p.lo) == len(p.drawn) == len(p.chamfers)
        assert p.lo.min() >= -0.5 and p.hi.max() <= 1.0 and p.lo[:, 2].min() >= 0.0
        if name in TEMPLATES:
            own = len(TEMPLATES[name])
            assert p.drawn.sum() == own and len(p.slots) == own + len(cues.get(name, []))
        if name not in UNNORMALISED:
            np.testing.assert_allclose([p.lo.min(0), p.hi.max(0)], [[-0.5, -0.5, 0.0], [0.5, 0.5, 1.0]], atol=1e-12)


def test_world_2_gives_vehicles_lights_front_and_back_and_people_hair_behind():
    """The cues sit on the side their real counterparts have them: +x is the heading."""
    for name in ("car", "truck", "bus", "motorcycle", "bicycle"):
        p = template_parts(name, 2)
        slot = np.array(p.slots)
        front, back = slot == "headlight", slot == "taillight"
        assert front.any() and np.allclose(p.hi[front, 0], 0.5) and (p.lo[front, 0] > 0.48).all(), name
        assert back.any() and np.allclose(p.lo[back, 0], -0.5) and (p.hi[back, 0] < -0.48).all(), name
    for name in ("pedestrian", "pedestrian_walking", "pedestrian_sitting"):
        p = template_parts(name, 2)
        hair, head = np.array(p.slots) == "hair", np.array(p.slots) == "skin"
        middle = (p.lo[head, 0] + p.hi[head, 0]) / 2
        assert hair.sum() == 1 and p.lo[hair, 0] < p.lo[head, 0] and p.hi[hair, 0] <= middle


def test_world_3_lamps_face_their_ends_and_glass_is_raked_more_in_front():
    """White lamps nearer the front than any red one, for every vehicle and cycle; a car's windscreen slopes
    further than its rear window, and people's shoes reach forward of their hair."""
    for name in ("car", "truck", "bus", "construction_vehicle", "motorcycle", "bicycle"):
        p = template_parts(name, 3)
        slot = np.array(p.slots)
        head, tail = slot == "headlamp", slot == "taillamp"
        assert head.any() and tail.any() and p.lo[head, 0].min() > p.hi[tail, 0].max(), name
    (front, back) = CHAMFERS["car"][1]
    assert front[0] > back[0] and front[1] == back[1] == 1.0     # the windscreen's run is longer for the same rise
    for name in ("pedestrian", "pedestrian_walking", "pedestrian_sitting"):
        p = template_parts(name, 3)
        slot = np.array(p.slots)
        assert p.hi[slot == "shoe", 0].max() > p.hi[slot == "hair", 0].max(), name


def test_chamfer_planes_cut_through_their_points():
    """The front plane passes through (x1 - du L, top) and (x1, top - dv H), the back one mirrored; the part's
    centre and bottom are inside, the cut corner outside."""
    lo, hi = np.array([[-2.0, -1.0, 0.0]]), np.array([[2.0, 1.0, 1.0]])
    planes = chamfer_planes(lo, hi, np.array([[[0.25, 0.5], [0.1, 1.0]]]))
    front, back = planes[0]
    for plane, pts in ((front, [(1.0, 0, 1.0), (2.0, 0, 0.5)]), (back, [(-1.6, 0, 1.0), (-2.0, 0, 0.0)])):
        np.testing.assert_allclose(np.array(pts) @ plane[:3], plane[3], atol=1e-12)
        np.testing.assert_allclose(np.linalg.norm(plane[:3]), 1.0)
    inside = lambda p: all(np.dot(pl[:3], p) <= pl[3] + 1e-12 for pl in planes[0])  # noqa: E731
    assert inside([0, 0, 0.5]) and inside([2.0, 0, 0.0]) and not inside([1.9, 0, 0.95]) and not inside([-1.9, 0, 0.9])
    none = chamfer_planes(lo, hi, np.zeros((1, 2, 2)))
    np.testing.assert_array_equal(none[0], [[0, 0, 0, 1], [0, 0, 0, 1]])


def test_world_3_writes_world_2s_boxes_motion_and_draws():
    """Same things, sizes, poses over time and ego motion; every part both worlds share keeps its colour and
    texture offset, so only the cue parts and their shapes differ."""
    two, three = (build_world(SynthConfig(world=w), 0) for w in (2, 3))
    assert [(t.category, t.template, t.rider) for t in two.things] == [(t.category, t.template, t.rider)
                                                                       for t in three.things]
    np.testing.assert_array_equal(two.scenery.size, three.scenery.size)
    for t in (0.0, 3.3, 9.5):
        np.testing.assert_array_equal(two.poses(t)[0], three.poses(t)[0])
        np.testing.assert_array_equal(two.poses(t)[1], three.poses(t)[1])
        np.testing.assert_array_equal(two.ego2global(t), three.ego2global(t))
    drawn = np.concatenate([(rider_parts if t.rider else template_parts)(t.template, 3).drawn for t in three.things])
    base2 = np.concatenate([(rider_parts if t.rider else template_parts)(t.template, 2).drawn for t in two.things])
    np.testing.assert_array_equal(three.scenery.colour[drawn], two.scenery.colour[base2])
    np.testing.assert_array_equal(three.scenery.seed[drawn], two.scenery.seed[base2])
    assert (three.scenery.seed[~drawn] == 0).all() and (~drawn).sum() > (~base2).sum()


def test_world_2_draws_everything_else_as_world_1():
    one, two = (build_world(SynthConfig(world=w), 0) for w in (1, 2))
    np.testing.assert_array_equal([t.size for t in one.things], [t.size for t in two.things])
    drawn = np.concatenate([(rider_parts if t.rider else template_parts)(t.template, 2).drawn for t in two.things])
    assert (~drawn).any() and len(drawn) == len(one.scenery.colour) + (~drawn).sum()
    np.testing.assert_array_equal(two.scenery.colour[drawn], one.scenery.colour)
    np.testing.assert_array_equal(two.scenery.seed[drawn], one.scenery.seed)


def test_world_versions_are_checked_and_old_stores_read_as_world_1():
    assert SynthConfig().world == 3
    with pytest.raises(StageError, match="world versions are 1"):
        SynthConfig(world=4)
    assert stored_config({"synth": {"scenes": 2, "val_scenes": 1}}).synth.world == 1
    assert stored_config({"synth": {"world": 2}}).synth.world == 2
