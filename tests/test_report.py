"""Tests of hil.reporting.report: the paper's statistics tables (text and CSV) and the Mollweide coverage map."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest
from matplotlib.image import imread

from hil.reporting.report import (StatsRow, coverage_map, directions_to_lonlat, format_ratio, reachability_table,
                        write_csv)

#: The paper's counts (Table "Trajectory poses statistics"), used as our own test numbers.
ROWS = [
    StatsRow("straight", "circular", "", 900, 900, 900, 896),
    StatsRow("straight", "spherical", "", 1200, 909, 867, 860),
    StatsRow("curved", "circular", "", 900, 835, 835, 833),
    StatsRow("curved", "spherical", "", 1200, 979, 965, 946),
    StatsRow("curved", "spherical", "table_only", 1200, 1010, None, None),
]


# ---------------------------------------------------------------------------------------
# formatting

@pytest.mark.parametrize("num, den, text", [
    (909, 1200, "909 / 1200 (75.8 %)"),    # 75.75 % rounds half up
    (900, 900, "900 / 900 (100.0 %)"),
    (835, 900, "835 / 900 (92.8 %)"),      # 92.777...
    (979, 1200, "979 / 1200 (81.6 %)"),    # 81.583...
    (1, 16, "1 / 16 (6.3 %)"),             # 6.25 exactly: half up, not half even
    (1, 2000, "1 / 2000 (0.1 %)"),         # 0.05 exactly
    (0, 5, "0 / 5 (0.0 %)"),
    (0, 0, "0 / 0 (n/a)"),
    (None, 10, "n/a"),
])
def test_format_ratio(num, den, text):
    assert format_ratio(num, den) == text


def test_stats_row_rejects_impossible_counts():
    with pytest.raises(ValueError, match="planned = 1201 exceeds potential = 1200"):
        StatsRow("straight", "spherical", "", 1200, 1201)
    with pytest.raises(ValueError, match="executed = 910 exceeds planned"):
        StatsRow("straight", "spherical", "", 1200, 909, 910)
    with pytest.raises(ValueError, match="non-negative"):
        StatsRow("straight", "spherical", "", -1, 0)
    with pytest.raises(ValueError, match="calibrated is given but executed is not"):
        StatsRow("straight", "spherical", "", 10, 5, None, 3)


# ---------------------------------------------------------------------------------------
# tables

def _cells(table_text: str, title: str) -> dict[tuple[str, str], str]:
    """The cells of one markdown table of ``reachability_table`` output, by (row, column)."""
    block = table_text.split(f"**{title}**", 1)[1].split("**", 1)[0]
    lines = [ln for ln in block.splitlines() if ln.startswith("|")]
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    out = {}
    for ln in lines[2:]:
        cols = [c.strip() for c in ln.strip("|").split("|")]
        for h, c in zip(header[1:], cols[1:], strict=False):
            out[(cols[0], h)] = c
    return out


def test_table_has_the_three_statistics():
    text = reachability_table(ROWS)
    reach = _cells(text, "Reachability statistics")
    assert reach[("straight", "spherical")] == "909 / 1200 (75.8 %)"
    assert reach[("curved", "circular")] == "835 / 900 (92.8 %)"
    assert reach[("curved", "spherical (table_only)")] == "1010 / 1200 (84.2 %)"
    assert reach[("straight", "spherical (table_only)")] == "-"
    execu = _cells(text, "Trajectory execution statistics")
    assert execu[("straight", "spherical")] == "867 / 909 (95.4 %)"
    assert execu[("curved", "circular")] == "835 / 835 (100.0 %)"
    assert execu[("curved", "spherical (table_only)")] == "n/a"
    cal = _cells(text, "Calibration statistics")
    assert cal[("straight", "spherical")] == "860 / 867 (99.2 %)"
    assert cal[("curved", "spherical")] == "946 / 965 (98.0 %)"
    # columns line up: every table line of a block has the same length
    for block in text.split("\n\n"):
        widths = {len(ln) for ln in block.splitlines() if ln.startswith("|")}
        assert len(widths) <= 1


def test_planning_only_table_has_only_reachability():
    text = reachability_table([StatsRow("curved", "spherical", "", 1200, 979)])
    assert "Reachability statistics" in text and "979 / 1200 (81.6 %)" in text
    assert "execution" not in text.lower() and "Calibration" not in text


def test_table_rejects_duplicate_experiments():
    with pytest.raises(ValueError, match="two rows"):
        reachability_table([ROWS[0], ROWS[0]])


def test_csv_has_counts_and_percentages(tmp_path):
    path = write_csv(tmp_path / "sub" / "stats.csv", ROWS)
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == len(ROWS)
    r = rows[1]
    assert (r["gripper"], r["trajectory"], r["variant"]) == ("straight", "spherical", "")
    assert (r["potential"], r["planned"], r["executed"], r["calibrated"]) == ("1200", "909", "867", "860")
    assert (r["reachability_pct"], r["execution_pct"], r["calibration_pct"]) == ("75.8", "95.4", "99.2")
    assert r["reachability"] == "909 / 1200 (75.8 %)"
    last = rows[-1]
    assert last["variant"] == "table_only" and last["executed"] == "" and last["execution_pct"] == ""
    assert last["reachability_pct"] == "84.2"
    # the percentage columns agree with the counts (to the printed 0.05 %)
    for r in rows:
        assert abs(float(r["reachability_pct"]) - 100 * int(r["planned"]) / int(r["potential"])) <= 0.05 + 1e-9


# ---------------------------------------------------------------------------------------
# coverage map

def _sphere(n: int = 1200) -> tuple[np.ndarray, np.ndarray]:
    """n roughly uniform directions (Fibonacci sphere) as lon, lat in rad."""
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = k * math.pi * (3 - math.sqrt(5))
    d = np.stack([np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z], axis=1)
    return directions_to_lonlat(d)


def _red_pixels(path) -> int:
    """Pixels that are clearly red: R high, G and B low (anti-aliased grey or black never is)."""
    img = imread(path)
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return int(np.count_nonzero((r > 0.7) & (g < 0.35) & (b < 0.35)))


def _dark_pixels(path) -> int:
    img = imread(path)
    return int(np.count_nonzero(img[..., :3].max(axis=-1) < 0.25))


def _statuses(lon, lat, failed: bool) -> np.ndarray:
    st = np.where(lat < -0.4, "unreachable", "executed").astype("<U12")
    if failed:
        st[(lat > 0.2) & (lon > 2.0)] = "failed"
    return st


def test_coverage_map_writes_a_png_with_red_only_for_failures(tmp_path):
    lon, lat = _sphere()
    with_failed = coverage_map(tmp_path / "maps" / "failed.png", lon, lat, _statuses(lon, lat, True),
                               "straight gripper, spherical")
    without = coverage_map(tmp_path / "maps" / "clean.png", lon, lat, _statuses(lon, lat, False),
                           "straight gripper, spherical")
    for path in (with_failed, without):
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert path.stat().st_size > 20_000
        h, w = imread(path).shape[:2]
        assert 1000 <= w <= 2500 and 500 <= h <= 1500, (w, h)  # 10 x 5.6 in at 150 dpi, cropped tight
        assert 1.4 < w / h < 2.4  # a Mollweide ellipse is 2:1, plus title and legend
    assert _red_pixels(with_failed) > 100  # ~40 red dots of ~20 px each, plus the legend's
    assert _red_pixels(without) == 0


def test_coverage_map_draws_reached_way_points(tmp_path):
    lon, lat = _sphere()
    reached = coverage_map(tmp_path / "r.png", lon, lat, ["executed"] * lon.size, "all reached")
    none = coverage_map(tmp_path / "n.png", lon, lat, ["unreachable"] * lon.size, "none reached")
    # 1200 black crosses add many dark pixels; the faint unreachable dots add none
    assert _dark_pixels(reached) > _dark_pixels(none) + 10_000
    assert _red_pixels(none) == 0


def test_coverage_map_accepts_planned_and_wraps_longitude(tmp_path):
    lon, lat = _sphere(300)
    st = np.array(["planned", "unreachable", "executed"] * 100)
    path = coverage_map(tmp_path / "p.png", lon + 2 * math.pi, lat, st, "planning only")  # lon in [pi, 3pi]
    assert path.stat().st_size > 10_000 and _red_pixels(path) == 0


def test_coverage_map_rejects_bad_input(tmp_path):
    lon, lat = _sphere(10)
    with pytest.raises(ValueError, match="same length"):
        coverage_map(tmp_path / "x.png", lon, lat[:5], ["executed"] * 10, "t")
    with pytest.raises(ValueError, match="unknown status"):
        coverage_map(tmp_path / "x.png", lon, lat, ["reached"] * 10, "t")
    with pytest.raises(ValueError, match="lat_rad"):
        coverage_map(tmp_path / "x.png", lon, lat + 2.0, ["executed"] * 10, "t")
    assert not (tmp_path / "x.png").exists()


def test_directions_to_lonlat():
    lon, lat = directions_to_lonlat(np.array([[1.0, 0, 0], [0, 2.0, 0], [0, 0, -1.0], [-1.0, 0, 0]]))
    np.testing.assert_allclose(lon[:2], [0.0, math.pi / 2], atol=1e-15)
    np.testing.assert_allclose(lat, [0.0, 0.0, -math.pi / 2, 0.0], atol=1e-15)
    assert abs(abs(lon[3]) - math.pi) < 1e-15
