"""Interfaces §3: teaching and query CSVs, validated row by row, extra columns kept."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from compensation.errors import TeachingDataError
from compensation.teaching import (
    TeachingSet,
    format_query_csv,
    format_teaching_csv,
    format_teaching_row,
    parse_query_csv,
    parse_teaching_csv,
)
from config import RodfeedConfig

HEADER = "height_mm,translation_mm,angle_deg,x_mm,y_mm,z_mm,a_deg,b_deg,c_deg"
ROW = "100.1,-110,20.05,-1.2,1357,913.4,0,159.8,-90.1"

finite = st.floats(-1e4, 1e4, allow_nan=False)
label = st.text(
    st.characters(blacklist_categories=("Cs",), blacklist_characters="\r\n\x00"), max_size=12
)


@given(
    st.lists(
        st.tuples(
            st.tuples(*[st.floats(-5, 400)] * 3),
            st.tuples(*[finite] * 3, *[st.floats(-360, 360)] * 3),
            label,
            label,
        ),
        min_size=1,
        max_size=8,
    )
)
def test_round_trip_keeps_values_and_extra_columns(rows: list) -> None:  # type: ignore[type-arg]
    teaching = TeachingSet(
        np.array([r[0] for r in rows]),
        np.array([r[1] for r in rows]),
        ("label", "taught_at"),
        tuple((r[2], r[3]) for r in rows),
    )
    again = parse_teaching_csv(format_teaching_csv(teaching))
    np.testing.assert_array_equal(again.sensors, teaching.sensors)
    np.testing.assert_array_equal(again.poses, teaching.poses)
    assert again.extra_columns == ("label", "taught_at")
    assert again.extra_values == teaching.extra_values


def test_appended_row_parses_back() -> None:
    text = f"{HEADER},label\n{ROW},first\n"
    text += format_teaching_row([200.0, 0.0, 10.0], [1, 2, 3, 4, 5, 6], ["second"])
    teaching = parse_teaching_csv(text)
    assert len(teaching) == 2
    assert teaching.extra_values[1] == ("second",)
    assert teaching.source_lines == (2, 3)


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("", "empty file"),
        ("height_mm,translation_mm\n1,2\n", "header lacks column(s) angle_deg"),
        (f"{HEADER}\n", "no taught poses"),
        (f"{HEADER}\n{ROW}\n1,2,3\n", ":3: 3 fields"),
        (f"{HEADER}\n{ROW}\n{ROW.replace('159.8', 'abc')}\n", ":3: column 'b_deg': 'abc'"),
        (f"{HEADER}\n{ROW.replace('100.1', 'nan')}\n", ":2: column 'height_mm': nan is not finite"),
        (f"{HEADER}\n\n{ROW.replace('20.05', '1e9')}\n", ":3: column 'angle_deg'"),
        (f"{HEADER}\n{ROW.replace('159.8', '720')}\n", "beyond ±360"),
        (f"{HEADER},x_mm\n{ROW},1\n", "duplicate column(s) x_mm"),
        (f'{HEADER}\n{ROW}\n"unterminated\n', "fields"),
    ],
)
def test_bad_rows_name_the_line(config: RodfeedConfig, text: str, fragment: str) -> None:
    with pytest.raises(TeachingDataError) as info:
        parse_teaching_csv(text, "teach.csv", config.sensors)
    message = str(info.value)
    assert message.startswith("teach.csv")
    assert fragment in message


def test_implausible_sensor_value_is_refused(config: RodfeedConfig) -> None:
    with pytest.raises(TeachingDataError, match=r"teach.csv:2: column 'height_mm': 500"):
        parse_teaching_csv(
            f"{HEADER}\n{ROW.replace('100.1', '500')}\n", "teach.csv", config.sensors
        )


def test_columns_in_any_order_and_bom() -> None:
    header = "\ufeffx_mm,y_mm,z_mm,a_deg,b_deg,c_deg,height_mm,translation_mm,angle_deg"
    teaching = parse_teaching_csv(f"{header}\r\n1,2,3,4,5,6,7,8,9\r\n")
    np.testing.assert_array_equal(teaching.sensors, [[7, 8, 9]])
    np.testing.assert_array_equal(teaching.poses, [[1, 2, 3, 4, 5, 6]])


def test_queries_round_trip_and_errors() -> None:
    q = np.array([[1.5, -2.0, 3.25], [400.0, 440.0, -90.0]])
    np.testing.assert_array_equal(parse_query_csv(format_query_csv(q)).sensors, q)
    with pytest.raises(TeachingDataError, match=r"q.csv:3: column 'angle_deg'"):
        parse_query_csv("height_mm,translation_mm,angle_deg\n1,2,3\n1,2,x\n", "q.csv")
