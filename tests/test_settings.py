"""Settings from one source (geotiles.settings, geotiles.cli.settings): a field's default, help,
unit and range make both its check in Python and its command-line option."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import click
import pytest
from click.testing import CliRunner

from geotiles.cli import main
from geotiles.cli.settings import pop_settings, setting_option, setting_options
from geotiles.cut import CutOptions
from geotiles.degrade import DegradeSettings
from geotiles.errors import InputError
from geotiles.flight import FlightConfig
from geotiles.settings import Spec, check_settings, flag_name, setting, specs
from geotiles.simulate import SimulateConfig

SETTINGS = [CutOptions, SimulateConfig, FlightConfig, DegradeSettings]


@dataclass(frozen=True)
class Survey:
    spacing_m: float = setting(20.0, "Distance between locations.", unit="m", low=0, low_open=True)
    share: float = setting(0.5, "A share.", low=0, high=1, high_open=True, flag="--part",
                           aliases=("--old-share",))
    passes: int = setting(2, "How many passes.", low=1, high=9)
    mode: str = setting("fast", "How.", choices=("fast", "slow"))
    heights_m: tuple[float, ...] = setting((1.0, 2.0), "Heights.", unit="m", low=0, low_open=True)
    gains: tuple[float, float] = setting((1.0, 1.0), "Two gains.", low=0, count=2)
    offset: float | None = setting(None, "An offset [default: none].")
    loud: bool = setting(False, "Say more.")

    def __post_init__(self):
        check_settings(self)


@click.command()
@setting_options(Survey)
def survey(**values):
    click.echo(repr(Survey(**pop_settings(Survey, values))))


@pytest.mark.parametrize("changes, words", [
    ({"spacing_m": -1.0}, "spacing_m must be > 0 m, not -1"),
    ({"share": 1.0}, "share must be >= 0 and < 1, not 1"),
    ({"passes": 0}, "passes must be 1 to 9, not 0"),
    ({"passes": 2.5}, "passes must be a whole number, not 2.5"),
    ({"mode": "quick"}, "mode must be one of fast, slow, not 'quick'"),
    ({"heights_m": (1.0, -2.0)}, "heights_m must be > 0 m, not -2"),
    ({"heights_m": ()}, "heights_m may not be empty"),
    ({"gains": (1.0, 1.0, 1.0)}, "gains must have 2 values, not 3"),
    ({"spacing_m": None}, "spacing_m may not be empty"),
    ({"spacing_m": "20"}, "spacing_m must be a number, not '20'"),
])
def test_a_value_out_of_its_range_is_an_input_error_naming_the_field(changes, words):
    with pytest.raises(InputError) as caught:
        Survey(**changes)
    assert str(caught.value) == words
    assert "--" not in str(caught.value)  # the Python field, never a flag


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_numbers_that_are_not_finite_are_refused(value):
    with pytest.raises(InputError, match="spacing_m must be a finite number"):
        Survey(spacing_m=value)
    with pytest.raises(InputError, match="heights_m must be a finite number"):
        Survey(heights_m=(1.0, value))
    with pytest.raises(InputError, match="offset must be a finite number"):
        Survey(offset=value)


def test_the_generated_options_enforce_the_same_range_on_the_command_line():
    run = CliRunner().invoke
    assert run(survey, []).output.strip() == repr(Survey())
    given = run(survey, ["--spacing-m", "5", "--part", "0.25", "--passes", "3", "--mode", "slow",
                         "--heights-m", "10,20", "--heights-m", "30", "--gains", "2,3",
                         "--offset", "-1.5", "--loud"])
    assert given.exit_code == 0, given.output
    assert given.output.strip() == repr(Survey(5.0, 0.25, 3, "slow", (10.0, 20.0, 30.0), (2.0, 3.0),
                                               -1.5, True))
    assert run(survey, ["--old-share", "0.75"]).output.strip() == repr(Survey(share=0.75))
    for bad in (["--spacing-m", "0"], ["--spacing-m", "nan"], ["--part", "1"], ["--passes", "10"],
                ["--mode", "quick"], ["--heights-m", "1,-1"], ["--gains", "1,2,3"]):
        result = run(survey, bad)
        assert result.exit_code == 2 and bad[0] in result.output, (bad, result.output)


def test_help_states_the_unit_the_range_and_the_default():
    text = " ".join(CliRunner().invoke(survey, ["--help"]).output.split())
    assert "--spacing-m FLOAT Distance between locations. [m] [default: 20.0; x>0]" in text
    assert "--part, --old-share FLOAT A share. [default: 0.5; 0<=x<1]" in text
    assert "--passes INTEGER RANGE How many passes. [default: 2; 1<=x<=9]" in text
    assert "--mode [fast|slow] How. [default: fast]" in text
    assert "--heights-m V[,V...] Heights. [m, > 0] [default: 1,2]" in text
    assert "--gains V,V Two gains. [>= 0] [default: 1,1]" in text
    assert "--offset FLOAT An offset [default: none]. [finite]" in text
    assert "--loud Say more." in text


def test_an_unset_option_leaves_the_value_to_another_source_and_shows_the_default():
    @click.command()
    @setting_option(Survey, "spacing_m", unset=True)
    def partial(spacing_m):
        click.echo(repr(spacing_m))

    assert CliRunner().invoke(partial, []).output.strip() == "None"
    assert "[default: 20.0]" in CliRunner().invoke(partial, ["--help"]).output


@pytest.mark.parametrize("cls", SETTINGS, ids=lambda cls: cls.__name__)
def test_every_field_has_a_spec_and_a_default_that_passes_its_check(cls):
    fields = dataclasses.fields(cls)
    assert set(specs(cls)) == {f.name for f in fields}
    assert all(isinstance(spec, Spec) and spec.help for spec in specs(cls).values())
    check_settings(cls())  # each default passes its field's own check (and the cross-field ones)


@pytest.mark.parametrize("cls, changes, words", [
    (CutOptions, {"spacing_m": -1}, "spacing_m must be > 0 and <= 100000 m, not -1"),
    (CutOptions, {"max_invalid": 1.5}, "max_invalid must be 0 to 1, not 1.5"),
    (CutOptions, {"image_format": "tif"}, "image_format must be one of jpg, png, not 'tif'"),
    (SimulateConfig, {"altitudes_m": (80.0, 0.0)}, "altitudes_m must be > 0 and <= 10000 m, not 0"),
    (SimulateConfig, {"max_invalid": 1.0}, "max_invalid must be >= 0 and < 1, not 1"),
    (SimulateConfig, {"hfov_deg": 170.0, "max_tilt_deg": 20.0}, "would see the horizon"),
    (FlightConfig, {"frames": 1}, "frames must be 2 to 100000, not 1"),
    (FlightConfig, {"pattern": "spiral"}, "pattern must be one of lawnmower, random"),
    (FlightConfig, {"flights": 100_000}, "flights must be 1 to 10000, not 100000"),
    (FlightConfig, {"frame_interval_s": 1e-300}, "frame_interval_s must be 0.01 to 3600 s"),
    (FlightConfig, {"max_tilt_deg": 80.0}, "would see the horizon"),
    (DegradeSettings, {"white_balance": (1.0, 1.0)}, "white_balance must have 3 values, not 2"),
    (DegradeSettings, {"black_level": 0.5, "white_level": 0.4}, "black_level must be below white_level"),
    (DegradeSettings, {"block_px": 40}, "block_px must be a multiple of 16"),
    (DegradeSettings, {"crs": "nowhere"}, "crs 'nowhere' is not a CRS that PROJ knows"),
])
def test_the_settings_dataclasses_refuse_with_the_field_in_the_message(cls, changes, words):
    with pytest.raises(InputError, match=words.replace("(", r"\(")) as caught:
        cls(**changes)
    assert "--" not in str(caught.value)


def test_cut_help_lists_every_cut_option_field():
    text = CliRunner().invoke(main, ["cut", "--help"]).output
    for name, spec in specs(CutOptions).items():
        assert flag_name(name, spec) in text, name
    assert "--max-nodata" in text  # the flag users know stays, beside --max-invalid
    assert "--spacing" in text and "--size" in text


def test_the_commands_take_their_defaults_from_the_dataclasses():
    for name, cls in (("cut", CutOptions), ("simulate", SimulateConfig), ("fly", FlightConfig),
                      ("degrade", DegradeSettings)):
        command = main.get_command(None, name)
        context = click.Context(command)
        options = {param.name: param for param in command.params}
        for field, spec in specs(cls).items():
            if spec.option:
                option = options[field]
                value = option.process_value(context, option.get_default(context))
                assert value == getattr(cls(), field), (name, field)
