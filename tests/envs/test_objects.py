"""Procedural objects and the PartNet-Mobility loader (no simulator)."""

import json
import math
from collections import Counter

import numpy as np
import pytest

from actaim2.envs.objects import (
    CATEGORIES,
    ObjectAssetError,
    generate,
    list_procedural,
    load_partnet_mobility,
    procedural_object,
    resolve_object,
    write_design,
)


@pytest.fixture(scope="module")
def all_assets(tmp_cache):
    return {(c, i): procedural_object(c, i, cache_dir=tmp_cache) for c, i in list_procedural()}


def test_six_categories_with_at_least_eight_instances(all_assets):
    counts = Counter(c for c, _ in all_assets)
    assert set(counts) == set(CATEGORIES)
    assert all(n >= 8 for n in counts.values())


def test_generation_is_deterministic():
    for c in CATEGORIES:
        assert generate(c, 3).urdf.to_xml() == generate(c, 3).urdf.to_xml()
    assert generate("door", 0).urdf.to_xml() != generate("door", 1).urdf.to_xml()


def test_partnet_mobility_folder_format(all_assets):
    asset = all_assets[("storage_furniture", 0)]
    assert (asset.root / "mobility.urdf").is_file()
    meta = json.loads((asset.root / "meta.json").read_text())
    assert meta["model_cat"] == "StorageFurniture"
    lines = (asset.root / "semantics.txt").read_text().split("\n")
    assert any(line.split()[1:] == ["slider", "drawer"] for line in lines if line)


def test_instances_are_distinct_and_varied(all_assets):
    for cat in CATEGORIES:
        xmls = {generate(cat, i).urdf.to_xml() for i in range(8)}
        assert len(xmls) == 8, cat
        sizes = [all_assets[(cat, i)].bounds() for i in range(8)]
        extents = np.array([np.ptp(b, axis=0) for b in sizes])
        assert extents.std(0).max() > 0.01, f"{cat}: instances all have the same size"
    dof_counts = {cat: {len(all_assets[(cat, i)].joints) for i in range(8)} for cat in CATEGORIES}
    for cat in ("storage_furniture", "table", "refrigerator", "switch", "faucet"):
        assert len(dof_counts[cat]) > 1, f"{cat}: every instance has the same number of movable parts"
    types = {cat: {j.type for i in range(8) for j in all_assets[(cat, i)].joints} for cat in CATEGORIES}
    assert types["storage_furniture"] == {"prismatic", "revolute"}
    assert types["switch"] == {"prismatic", "revolute"}
    assert types["door"] == {"revolute"}
    assert types["table"] == {"prismatic"}


REALISTIC = {  # largest extent of the closed object, metres
    "faucet": (0.3, 0.8), "table": (0.6, 1.3), "storage_furniture": (0.35, 1.0),
    "door": (0.9, 1.5), "refrigerator": (0.7, 1.6), "switch": (0.3, 1.1),
}


def test_realistic_sizes(all_assets):
    for (cat, i), asset in all_assets.items():
        ext = np.ptp(asset.bounds(), axis=0).max()
        lo, hi = REALISTIC[cat]
        assert lo <= ext <= hi, f"{cat}:{i} is {ext:.2f} m"
        assert asset.bounds()[0, 2] >= -1e-4, f"{cat}:{i} goes below the floor"


def test_joint_limits_and_semantics(all_assets):
    for (cat, i), asset in all_assets.items():
        assert asset.joints, f"{cat}:{i} has no movable joint"
        for j in asset.joints:
            assert j.lower < j.upper
            if j.type == "revolute":
                assert j.upper - j.lower <= 2 * math.pi
            assert j.semantic, f"{cat}:{i} joint {j.name} has no semantic label"
        assert asset.handles, f"{cat}:{i} has no handle"


def test_middle_configuration_moves_parts_towards_the_robot(all_assets):
    asset = all_assets[("storage_furniture", 0)]  # two drawers
    closed, half = asset.bounds(), asset.bounds(asset.middle_qpos())
    assert half[0, 0] < closed[0, 0] - 0.05  # drawers slide out along -x
    door = all_assets[("refrigerator", 0)]
    assert door.bounds(door.middle_qpos())[0, 0] < door.bounds()[0, 0] - 0.1


def test_every_refrigerator_handle_is_where_the_arm_reaches(all_assets):
    """Placed, every refrigerator's handles are within the heights a horizontal approach reaches (about 0.5
    to 0.9 m); a two-door one's handles sit near the split between its doors. With each handle near its
    door's middle, refrigerator:1's were at 0.35 and 0.95 m, and no scripted interaction moved either door."""
    from actaim2.envs.scripted import scripted_keyposes
    from actaim2.envs.task import place_object

    for i in range(8):
        asset = all_assets[("refrigerator", i)]
        placement = place_object(asset)
        for j in asset.joints:
            z = float(scripted_keyposes(asset, placement, j.name, 1, mode="grasp").to_action()[1, 2])
            assert 0.45 <= z <= 0.8, (i, j.name, z)


def test_resolve_object_specs(tmp_cache):
    a = resolve_object("switch:2", cache_dir=tmp_cache)
    b = resolve_object("switch_2", cache_dir=tmp_cache)
    assert a.name == b.name == "switch_002"
    assert resolve_object(str(a.root)).name == "switch_002"
    with pytest.raises(ValueError, match="cannot resolve object 'sofa:1'"):
        resolve_object("sofa:1")
    with pytest.raises(ValueError, match="unknown category"):
        generate("sofa", 0)


# --- bad assets -----------------------------------------------------------------------------

def _folder(tmp_path, urdf: str, meta: dict | None = None):
    (tmp_path / "mobility.urdf").write_text(urdf)
    if meta is not None:
        (tmp_path / "meta.json").write_text(json.dumps(meta))
    return tmp_path


GOOD = """<robot name="t">
  <link name="base"><collision><geometry><box size="0.2 0.2 0.2"/></geometry></collision></link>
  <link name="lid"><collision><geometry>{geom}</geometry></collision></link>
  <joint name="hinge" type="{jtype}"><parent link="base"/><child link="lid"/>
    <axis xyz="0 1 0"/><limit lower="{lower}" upper="{upper}"/></joint>
</robot>"""


def _urdf(geom='<box size="0.2 0.2 0.02"/>', jtype="revolute", lower="0", upper="1.5"):
    return GOOD.format(geom=geom, jtype=jtype, lower=lower, upper=upper)


def test_good_minimal_asset_loads(tmp_path):
    asset = load_partnet_mobility(_folder(tmp_path, _urdf(), {"model_cat": "StorageFurniture", "scale": 2.0}))
    assert asset.scale == 2.0
    assert [(j.name, j.type, j.lower, j.upper) for j in asset.joints] == [("hinge", "revolute", 0.0, 1.5)]


def test_missing_urdf(tmp_path):
    with pytest.raises(ObjectAssetError, match=r"mobility.urdf: no such file"):
        load_partnet_mobility(tmp_path)


def test_malformed_urdf(tmp_path):
    path = _folder(tmp_path, "<robot name='x'><link name='a'></robot>")
    with pytest.raises(ObjectAssetError, match=r"mobility.urdf: malformed URDF"):
        load_partnet_mobility(path)


def test_missing_mesh_file(tmp_path):
    path = _folder(tmp_path, _urdf(geom='<mesh filename="textured_objs/original-1.obj"/>'))
    with pytest.raises(ObjectAssetError, match=r"link 'lid' references missing mesh file .*original-1.obj"):
        load_partnet_mobility(path)


def test_mesh_geometry_is_read_and_scaled(tmp_path):
    (tmp_path / "textured_objs").mkdir()
    (tmp_path / "textured_objs" / "p.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 2 0\nv 0 0 0.5\nf 1 2 3\n")
    asset = load_partnet_mobility(_folder(tmp_path, _urdf(geom='<mesh filename="textured_objs/p.obj"/>'),
                                          {"model_cat": "Faucet"}))
    # no scale in meta.json: scaled so the largest extent is the category's typical size
    assert np.isclose(np.ptp(asset.bounds(), axis=0).max(), 0.35)


def test_no_movable_joint(tmp_path):
    path = _folder(tmp_path, _urdf(jtype="fixed"))
    with pytest.raises(ObjectAssetError, match="no movable joint"):
        load_partnet_mobility(path)


def test_inverted_limits(tmp_path):
    path = _folder(tmp_path, _urdf(lower="1.0", upper="-1.0"))
    with pytest.raises(ObjectAssetError, match=r"joint 'hinge' has inverted or empty limits lower=1.0 >= upper=-1.0"):
        load_partnet_mobility(path)


def test_non_numeric_limits(tmp_path):
    path = _folder(tmp_path, _urdf(upper="wide"))
    with pytest.raises(ObjectAssetError, match=r"joint 'hinge' has non-numeric limits"):
        load_partnet_mobility(path)


def test_unknown_link_in_joint(tmp_path):
    path = _folder(tmp_path, _urdf().replace('<child link="lid"/>', '<child link="nope"/>'))
    with pytest.raises(ObjectAssetError, match="names unknown link 'nope'"):
        load_partnet_mobility(path)


def test_write_design_is_atomic_and_reused(tmp_path):
    d = generate("faucet", 2)
    p1 = write_design(d, tmp_path)
    mtime = (p1 / "mobility.urdf").stat().st_mtime_ns
    p2 = write_design(d, tmp_path)
    assert p1 == p2 and (p2 / "mobility.urdf").stat().st_mtime_ns == mtime
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp folders left
