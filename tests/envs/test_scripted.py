"""The scripted interactions (evaluation data only): which ones the catalog picks, and where a push lands."""

import numpy as np

from actaim2.envs.objects import procedural_object
from actaim2.envs.scripted import interaction_catalog, joint_frame, scripted_keyposes
from actaim2.envs.task import place_object


def _catalog(category, index):
    asset = procedural_object(category, index)
    placement = place_object(asset)
    return asset, placement, {(s["joint_name"], s["direction"]): s for s in interaction_catalog(asset, placement)}


def test_drawers_are_pulled_open_by_any_handle_and_pushed_closed():
    asset, _, cat = _catalog("table", 6)  # a drawer with a knob pull
    assert {h["kind"] for h in asset.handles} == {"knob"}
    assert cat[("joint_drawer_0", 1)]["mode"] == "grasp"
    assert cat[("joint_drawer_0", -1)]["mode"] == "push"


def test_a_lever_door_is_pushed_on_its_panel_and_never_pulled_by_its_lever():
    for index, opens_toward_robot in ((4, True), (7, False)):
        _, _, cat = _catalog("door", index)
        spec = cat[("joint_door_0", -1 if opens_toward_robot else 1)]  # closing it, or swinging it away
        assert spec["mode"] == "push" and spec["contact_scale"] < 1
        assert ("joint_door_0", 1 if opens_toward_robot else -1) not in cat  # that way needs a pull


def test_buttons_are_only_pressed():
    _, _, cat = _catalog("switch", 8)
    assert cat and all(d == 1 and s["mode"] == "push" for (_, d), s in cat.items())


def test_a_rocker_is_pressed_on_the_half_that_goes_in():
    asset, placement, cat = _catalog("switch", 0)
    pivot, axis, _ = joint_frame(asset, "joint_switch_0")
    offset = np.asarray(placement.position)
    heights = []
    for direction in (1, -1):
        kp = scripted_keyposes(asset, placement, **cat[("joint_switch_0", direction)])
        contact = kp.position[1].numpy() - offset
        heights.append(float(contact[2] - pivot[2]))
    assert heights[0] * heights[1] < 0  # the two directions press opposite halves
    kp = scripted_keyposes(asset, placement, **cat[("joint_switch_0", 1)])
    push = (kp.position[3] - kp.position[1]).numpy()
    assert push[0] > 0  # into the wall, away from the robot
