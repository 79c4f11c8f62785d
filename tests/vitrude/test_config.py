from dataclasses import dataclass, field

import pytest

from vitrude.config import dump_yaml, from_mapping, load_yaml_mapping, with_assignments
from vitrude.errors import ConfigError
from vitrude.sim.scene import SceneConfig, load_scene


@dataclass(frozen=True)
class Inner:
    rate_hz: float = 5.0
    name: str = "x"


@dataclass(frozen=True)
class Outer:
    inner: Inner = field(default_factory=Inner)
    pair: tuple[float, float] = (1.0, 2.0)
    count: int = 3
    maybe: float | None = None


def test_nested_mapping_builds_and_coerces_ints_to_floats():
    cfg = from_mapping(Outer, {"inner": {"rate_hz": 10}, "pair": [3, 4], "maybe": 2})
    assert cfg.inner.rate_hz == 10.0 and isinstance(cfg.inner.rate_hz, float)
    assert cfg.pair == (3.0, 4.0)
    assert cfg.maybe == 2.0


def test_typo_is_an_error_with_a_suggestion():
    with pytest.raises(ConfigError, match=r"inner\.rate_h: unknown key \(did you mean 'rate_hz'\?\)"):
        from_mapping(Outer, {"inner": {"rate_h": 10}})


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"count": 2.5}, "count: expected an integer"),
        ({"count": True}, "count: expected an integer"),
        ({"inner": {"name": 3}}, "inner.name: expected a string"),
        ({"pair": [1]}, "pair: expected 2 values"),
        ({"inner": 7}, "inner: expected a mapping"),
    ],
)
def test_wrong_types_are_errors(data, message):
    with pytest.raises(ConfigError, match=message):
        from_mapping(Outer, data)


def test_yaml_syntax_error_names_the_line(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("a: 1\nb: [1, 2\n")
    with pytest.raises(ConfigError, match=r"bad.yaml: not valid YAML at line"):
        load_yaml_mapping(path)


def test_scene_typo_in_file_names_file_and_key(tmp_path):
    path = tmp_path / "myscene.yaml"
    path.write_text("world:\n  row_lenght_m: 20\n")
    with pytest.raises(
        ConfigError, match=r"myscene.yaml: world.row_lenght_m: unknown key \(did you mean 'row_length_m'\?\)"
    ):
        load_scene(str(path))


def test_scene_value_checks():
    with pytest.raises(ConfigError, match="route.alleys"):
        load_scene("tiny", {"route": {"alleys": [0, 5]}})
    with pytest.raises(ConfigError, match="speed"):
        load_scene("tiny", {"route": {"speed_row_mps": 2.0}})
    with pytest.raises(ConfigError, match="profile"):
        load_scene("tiny", {"camera": {"profile": "thermal"}})


def test_unknown_scene_name_lists_the_known_ones():
    with pytest.raises(ConfigError, match="unknown scene 'nope'.*default.*tiny"):
        load_scene("nope")


def test_effective_scene_yaml_round_trips(tmp_path):
    scene = load_scene("default")
    path = tmp_path / "scene.yaml"
    path.write_text(dump_yaml(scene))
    again = load_scene(str(path))
    assert again == scene
    assert isinstance(again, SceneConfig)


def test_assignments_set_nested_settings_and_leave_the_rest():
    base = Outer(inner=Inner(name="y"), count=5)
    cfg = with_assignments(base, ["inner.rate_hz=12.5", "pair=[0, 1]", "maybe=null", "count=7"])
    assert cfg == Outer(inner=Inner(rate_hz=12.5, name="y"), pair=(0.0, 1.0), maybe=None, count=7)
    assert with_assignments(base, []) == base
    # a number in exponent form without a dot (PyYAML reads 1e9 as a string) is a number
    assert with_assignments(base, ["inner.rate_hz=1e9"]).inner.rate_hz == 1e9
    assert with_assignments(base, ["inner.rate_hz=-2.5E-3"]).inner.rate_hz == -2.5e-3


def test_assignments_set_the_back_ends_settings():
    """The vineyard defaults of the back end, one setting changed per section (and a section
    that was None, the loop closure, made from its defaults), the rest as they were."""
    from dataclasses import replace

    from slam.loop_closure import RegistrationSettings
    from vitrude.pipeline import localize_settings

    base = localize_settings()
    cfg = with_assignments(
        base, ["association.gate_probability=0.99", "slam.relinearize_skip=1", "loop_closure.search_m=3"]
    )
    assert cfg == replace(
        base,
        association=replace(base.association, gate_probability=0.99),
        slam=replace(base.slam, relinearize_skip=1),
        loop_closure=RegistrationSettings(search_m=3.0),
    )


@pytest.mark.parametrize(
    "assignment, message",
    [
        ("count", "expected KEY=VALUE"),
        ("inner..rate_hz=1", "expected KEY=VALUE"),
        ("inner.rate=1", "inner.rate: unknown key"),
        ("count=many", "count: expected an integer"),
        ("count=1e3", "count: expected an integer"),
        ("inner.rate_hz=1e", "inner.rate_hz: expected a number"),
        ("pair=[1, 2", "not YAML"),
    ],
)
def test_bad_assignments_are_one_config_error_naming_the_key(assignment, message):
    with pytest.raises(ConfigError, match=message):
        with_assignments(Outer(), [assignment])


def test_a_settings_check_that_fails_is_a_config_error_naming_the_assignment():
    from vitrude.pipeline import localize_settings

    with pytest.raises(ConfigError, match="loop_closure.step_m=0: registration search"):
        with_assignments(localize_settings(), ["loop_closure.step_m=0"])


def test_a_camera_gives_the_diameters_their_least_width_and_viewpoint():
    """``localize_settings(camera=...)``: the map's diameters from sightings at least
    MIN_DIAMETER_WIDTH_PX wide, seen from the camera's mount; without one, every width, from
    base_link; ``--set`` reaches them."""
    from vitrude.camera import Camera, CameraIntrinsics, CameraMount
    from vitrude.pipeline import MIN_DIAMETER_WIDTH_PX, localize_settings

    camera = Camera(CameraIntrinsics(fx_px=400.0, fy_px=400.0), CameraMount(x_m=0.35, y_m=-0.05))
    diameters = localize_settings(camera=camera).diameters
    assert diameters.min_width_rad == pytest.approx(MIN_DIAMETER_WIDTH_PX / 400.0)
    assert diameters.viewpoint_xy_m == pytest.approx((0.35, -0.05))
    assert localize_settings().diameters.min_width_rad == 0.0
    assert localize_settings().diameters.viewpoint_xy_m == (0.0, 0.0)
    changed = with_assignments(localize_settings(camera=camera), ["diameters.viewpoint_xy_m=[0.1, 0]"]).diameters
    assert changed.viewpoint_xy_m == (0.1, 0.0) and changed.min_width_rad == diameters.min_width_rad
