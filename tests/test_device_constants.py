"""The devices' numbers, defined once on the host side: the servos' ticks per
turn (`host/dynamixel/control_table.py`) and the sensor board's ADC
(`host/spec.py`). The C side (firmware, simavr harness) keeps its own copies;
these tests hold them to the Python ones."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest

from rpgrip.host.dynamixel import (
    TICKS_PER_TURN,
    XM430_W350,
    XM540_W270,
    Register,
    rad_to_ticks,
    ticks_to_rad,
)
from rpgrip.host.spec import (
    ADC_MAX_COUNT,
    ADC_REF_MV,
    ADC_STEPS,
    counts_from_millivolts,
    millivolts_from_counts,
)

ROOT = Path(__file__).resolve().parents[1]
LSB_MV = ADC_REF_MV / ADC_STEPS


def c_source(relative: str) -> str:
    return (ROOT / relative).read_text()


# --- servo position ticks -----------------------------------------------------------


def test_ticks_per_turn_is_the_x_series_resolution():
    assert TICKS_PER_TURN == 4096
    assert ticks_to_rad(TICKS_PER_TURN) == 2 * math.pi
    assert ticks_to_rad(TICKS_PER_TURN // 2) == math.pi


@pytest.mark.parametrize("table", [XM430_W350, XM540_W270], ids=lambda t: t.model_name)
def test_the_control_tables_position_unit_is_the_same_conversion(table):
    for register in (Register.GOAL_POSITION, Register.PRESENT_POSITION):
        spec = table[register]
        for ticks in (-10_000, -1, 0, 1, 2048, 4095, 6144, 1_000_003):
            assert spec.to_si(ticks) == ticks_to_rad(ticks)
        for rad in (-7.0, 0.0, 1e-4, 1.0, math.pi, 3 * 3.14159, 40.0):
            assert spec.from_si(rad) == rad_to_ticks(rad)


def test_rad_to_ticks_rounds_to_the_nearest_tick():
    half = ticks_to_rad(0.5)
    assert rad_to_ticks(ticks_to_rad(1234)) == 1234
    assert rad_to_ticks(ticks_to_rad(1234) + 0.9 * half) == 1234
    assert rad_to_ticks(ticks_to_rad(1234) - 0.9 * half) == 1234
    assert rad_to_ticks(ticks_to_rad(1234) + 1.1 * half) == 1235
    assert all(rad_to_ticks(ticks_to_rad(t)) == t for t in range(-5000, 50_000, 7))


# --- the sensor board's ADC ---------------------------------------------------------


def test_adc_is_ten_bits_on_a_five_volt_reference():
    assert (ADC_REF_MV, ADC_STEPS, ADC_MAX_COUNT) == (5000.0, 1024, 1023)


def test_counts_follow_the_datasheet_floor():
    """ATmega328P: ADC = floor(Vin * 1024 / Vref), 0..1023."""
    assert counts_from_millivolts(0.0) == 0
    assert counts_from_millivolts(-50.0) == 0
    assert counts_from_millivolts(0.999 * LSB_MV) == 0
    assert counts_from_millivolts(LSB_MV) == 1
    assert counts_from_millivolts(2500.0) == 512
    assert counts_from_millivolts(1023 * LSB_MV) == 1023
    assert counts_from_millivolts(ADC_REF_MV) == 1023  # full scale reads 1023, not 1024
    assert counts_from_millivolts(9000.0) == 1023
    for counts in range(ADC_STEPS):
        assert counts_from_millivolts(millivolts_from_counts(counts)) == counts
        assert counts_from_millivolts(millivolts_from_counts(counts + 0.999)) == counts


def test_millivolts_from_counts_is_one_lsb_a_count():
    assert millivolts_from_counts(0) == 0.0
    assert millivolts_from_counts(1) == 5000.0 / 1024
    assert millivolts_from_counts(ADC_STEPS) == ADC_REF_MV


def test_the_firmware_clamps_filtered_counts_at_the_adc_maximum():
    src = c_source("firmware/rpgrip_sensor_board/lowpass_filter.cpp")
    clamps = re.findall(r"y > (\d+) \? (\d+)", src)
    assert clamps, "the filter's clamp to the ADC range is not where this test looks"
    assert all(int(a) == int(b) == ADC_MAX_COUNT for a, b in clamps), clamps


def test_the_firmware_uses_the_avcc_reference():
    src = c_source("firmware/rpgrip_sensor_board/adc_sampler.cpp")
    assert "ADMUX = _BV(REFS0)" in src  # REFS1:0 = 01: AVcc, the 5 V ADC_REF_MV


def test_the_simavr_harness_runs_the_chip_at_the_same_reference():
    src = c_source("firmware/simavr/harness.c")
    match = re.search(r"#define VREF_MV (\d+)u?\b", src)
    assert match, "no VREF_MV in the simavr harness"
    assert float(match.group(1)) == ADC_REF_MV


def test_the_simavr_board_drives_pins_up_to_the_same_reference():
    from rpgrip.sim.simavr_board import VREF_MV

    assert VREF_MV == ADC_REF_MV


def test_the_protocol_spec_states_the_same_range():
    spec = c_source("protocol/SPEC.md")
    assert f"0..{ADC_MAX_COUNT} (10 bit, reference AVcc)" in spec
