"""Scene files: bundled scenes load, and every schema error names its field."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest

from hardware.errors import SceneError
from hardware.sim.fields import load_toml
from hardware.sim.scene import SCENES_DIR, bundled_scene_names, load_scene, parse_scene
from hardware.sim.world import World


def test_bundled_scenes_are_the_documented_ones():
    assert bundled_scene_names() == ["calibration", "concentric", "materials", "porcine"]


@pytest.mark.parametrize("name", ["materials", "concentric", "porcine", "calibration"])
def test_bundled_scene_loads_with_samples_mics_camera(name):
    scene = load_scene(name)
    assert scene.name == name
    assert len(scene.microphones) == 2
    assert scene.camera.width == 640 and scene.camera.height == 480
    transform = scene.camera.camera_to_stage()
    # The camera looks down onto the table: its z axis points toward -Z of the stage.
    assert transform[2, 2] < -0.8


def test_materials_scene_has_the_four_paper_samples_large_enough_for_a_raster():
    scene = load_scene("materials")
    world = World(scene)
    import numpy as np

    from tests.conftest import raster_points

    for name in ("pla15", "pla5", "tpu", "porcine"):
        sample = scene.sample(name)
        assert sample.material == name
        # the tip (1 mm radius) of every raster point lands fully on the sample
        points = raster_points(sample.center_xy_mm)
        pad = np.concatenate(
            [points + d for d in ([0, 0], [1.5, 0], [-1.5, 0], [0, 1.5], [0, -1.5])]
        )
        materials = set(world.material_at(pad))
        assert materials == {name}


def test_concentric_stack_order_and_sizes():
    scene = load_scene("concentric")
    base, middle, top = scene.samples
    assert (base.material, middle.material, top.material) == ("pla15", "pla5", "tpu")
    assert base.radius_mm > middle.radius_mm > top.radius_mm
    assert middle.base_z_mm == base.top_z_mm and top.base_z_mm == middle.top_z_mm


def test_porcine_scene_has_curved_boundary_and_uneven_surface():
    import numpy as np

    scene = load_scene("porcine")
    world = World(scene)
    xs = np.linspace(70, 130, 61)
    # walk up in y along several x: the muscle/fat switch happens at different y (curved)
    switch_y = []
    for x in xs[::10]:
        ys = np.linspace(80, 130, 501)
        names = world.material_at(np.stack([np.full_like(ys, x), ys], axis=1))
        switch = next(y for y, n in zip(ys, names) if n == "fat")
        switch_y.append(switch)
    assert np.ptp(switch_y) > 5.0
    heights = world.surface(np.stack([xs, np.full_like(xs, 90.0)], axis=1)).height_mm
    assert np.ptp(heights) > 0.3


def _base() -> dict:
    return load_toml(SCENES_DIR / "concentric.toml")


def _mutate(path: list, value) -> dict:
    table = copy.deepcopy(_base())
    node = table
    for key in path[:-1]:
        node = node[key]
    if value is _DELETE:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return table


_DELETE = object()

CASES = [
    (["name"], _DELETE, "name: required field is missing"),
    (["samples", 0, "radius_mm"], -3.0, "samples[0].radius_mm: must be > 0"),
    (["samples", 1, "material"], "unobtainium", "samples[1].material: unknown material"),
    (["samples", 1, "colour"], "red", "samples[1].colour: unknown field"),
    (["samples", 2, "on"], "nowhere", "samples[2].on: no earlier sample named 'nowhere'"),
    (["samples", 0, "shape"], "sphere", "samples[0].shape: must be one of"),
    (["samples", 0, "center_xy_mm"], [1.0], "samples[0].center_xy_mm: expected 2 numbers"),
    (
        ["samples", 0, "center_xy_mm"],
        [190.0, 100.0],
        "samples[0].shape: sample 'base' extends outside",
    ),
    (["samples", 0, "height_mm"], "tall", "samples[0].height_mm: expected a number"),
    (["microphones", 1, "position_mm"], [1, 2], "microphones[1].position_mm: expected 3 numbers"),
    (["camera", "look_at_mm"], [100.0, 20.0, 340.0], "camera.look_at_mm: must differ"),
    (["camera", "fx"], 0, "camera.fx: must be > 0"),
    (["stage", "safe_z_mm"], 500.0, "stage.safe_z_mm: must lie within the Z travel"),
    (["camera"], _DELETE, "camera: required table is missing"),
]


@pytest.mark.parametrize(("path", "value", "message"), CASES)
def test_schema_error_names_the_field(path, value, message):
    with pytest.raises(SceneError) as info:
        parse_scene(_mutate(path, value), source=Path("concentric.toml"))
    assert message in str(info.value)
    assert str(info.value).startswith("concentric.toml: ")


def test_self_intersecting_polygon_is_refused():
    table = load_toml(SCENES_DIR / "porcine.toml")
    table["samples"][2]["vertices_xy_mm"] = [[60, 60], [120, 120], [120, 60], [60, 120]]
    with pytest.raises(
        SceneError, match=r"samples\[2\]\.vertices_xy_mm: polygon is self-intersecting"
    ):
        parse_scene(table)


def test_relief_deeper_than_the_sample_is_refused():
    table = load_toml(SCENES_DIR / "porcine.toml")
    table["samples"][1]["relief"]["amplitude_mm"] = 5.0
    with pytest.raises(SceneError, match=r"samples\[1\]\.relief\.amplitude_mm"):
        parse_scene(table)


def test_one_microphone_is_refused():
    table = _base()
    table["microphones"] = table["microphones"][:1]
    with pytest.raises(SceneError, match="microphones: expected at least 2 entries"):
        parse_scene(table)


def test_invalid_toml_names_the_file(tmp_path):
    bad = tmp_path / "broken.toml"
    bad.write_text("name = \n")
    with pytest.raises(SceneError, match=r"broken\.toml: not valid TOML"):
        load_scene(bad)


def test_unknown_bundled_name_lists_the_bundled_scenes():
    with pytest.raises(
        SceneError, match="bundled scenes: calibration, concentric, materials, porcine"
    ):
        load_scene("nope")


def test_user_scene_with_its_own_material_needs_no_code(tmp_path):
    text = (SCENES_DIR / "concentric.toml").read_text()
    text = text.replace('material = "tpu"', 'material = "silicone"')
    text = text.replace('boundary_of = "tpu"', 'boundary_of = "silicone"')
    text += """
[materials.silicone]
label = "Ecoflex 00-30"
kind = "tissue"
color_rgb = [200, 120, 200]
stiffness_n_per_mm = 0.9
stiffness_sd_n_per_mm = 0.05
contact_exponent = 1.5
modes_hz = [300.0]
mode_loss_factors = [0.8]
mode_gains = [1.0]
"""
    path = tmp_path / "silicone.toml"
    path.write_text(text)
    scene = load_scene(path)
    assert scene.sample("top").material == "silicone"
    assert scene.materials["silicone"].stiffness_n_per_mm == 0.9


def test_custom_material_errors_name_the_field(tmp_path):
    text = (SCENES_DIR / "concentric.toml").read_text()
    text += """
[materials.gel]
kind = "tissue"
color_rgb = [1, 2, 3]
stiffness_n_per_mm = 0.9
stiffness_sd_n_per_mm = 0.05
contact_exponent = 1.5
modes_hz = [300.0, 600.0]
mode_loss_factors = [0.8]
mode_gains = [1.0, 0.5]
"""
    path = tmp_path / "gel.toml"
    path.write_text(text)
    with pytest.raises(
        SceneError, match=r"gel\.toml: materials\.gel\.mode_loss_factors: expected 2 numbers"
    ):
        load_scene(path)


def test_the_boundary_material_defaults_to_the_last_samples_and_must_be_in_the_scene(tmp_path):
    """``boundary_of``: what every browser colours by at first; a material the scene
    does not have is refused by name."""
    assert load_scene("concentric").boundary_of == "tpu"
    assert load_scene("materials").boundary_of == "porcine"  # the last sample's
    text = (SCENES_DIR / "concentric.toml").read_text()
    wrong = tmp_path / "wrong.toml"
    wrong.write_text(text.replace('boundary_of = "tpu"', 'boundary_of = "porcine"'))
    with pytest.raises(SceneError, match="boundary_of: must be one of pla15, pla5, tpu"):
        load_scene(wrong)


GEL = {
    "kind": '"tissue"',
    "color_rgb": "[1, 2, 3]",
    "stiffness_n_per_mm": "0.9",
    "stiffness_sd_n_per_mm": "0.05",
    "contact_exponent": "1.5",
    "modes_hz": "[300.0]",
    "mode_loss_factors": "[0.8]",
    "mode_gains": "[1.0]",
}


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("contact_exponent", "3.0", "contact_exponent: must be in 1 to 2 (got 3)"),
        ("stiffness_n_per_mm", "5000", "stiffness_n_per_mm: must be > 0 and <= 1000 (got 5000)"),
        ("relaxation_fraction", "0.95", "relaxation_fraction: must be in 0 to 0.9 (got 0.95)"),
        ("relaxation_time_s", "0", "relaxation_time_s: must be in 0.01 to 10000 (got 0)"),
        ("heterogeneity_wavelength_mm", "0.1", "must be in 0.5 to 100 (got 0.1)"),
        ("crackle", "50", "crackle: must be in 0 to 10 (got 50)"),
        ("modes_hz", "[5.0]", "modes_hz: each mode must be in 20 Hz to 20 kHz"),
        ("mode_gains", "[-1.0]", "mode_gains: each gain must be in 0 to 10"),
    ],
)
def test_a_material_value_outside_its_range_names_the_file_the_key_and_the_range(
    tmp_path, key, value, message
):
    fields = {**GEL, key: value}
    text = (SCENES_DIR / "concentric.toml").read_text() + "\n[materials.gel]\n"
    text += "".join(f"{k} = {v}\n" for k, v in fields.items())
    path = tmp_path / "gel.toml"
    path.write_text(text)
    with pytest.raises(SceneError) as info:
        load_scene(path)
    assert str(info.value).startswith(f"gel.toml: materials.gel.{key}: ")
    assert message in str(info.value)
