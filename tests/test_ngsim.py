"""NGSIM loader: real pairs, raw/CSV formats, validation with line numbers, smoothing, writer."""

from __future__ import annotations

import datetime as dt
import gzip
import warnings
import zoneinfo

import numpy as np
import pandas as pd
import pytest

from birl.domains.ngsim import (
    COLUMNS,
    RAW_COLUMNS,
    SKIP_KINDS,
    NGSIMFormatError,
    NGSIMFormatWarning,
    _sema,
    read_ngsim,
    read_pairs,
    smooth_kinematics,
    write_ngsim,
)

T0_MS = 1113433136100  # 2005-04-13 15:58:56.1 PDT
CSV_HEADER = (
    "Vehicle_ID,Frame_ID,Total_Frames,Global_Time,Local_X,Local_Y,Global_X,Global_Y,v_length,"
    "v_Width,v_Class,v_Vel,v_Acc,Lane_ID,O_Zone,D_Zone,Int_ID,Section_ID,Direction,Movement,"
    "Preceding,Following,Space_Headway,Time_Headway,Location"
)


def frame(rng, n_veh=3, n_frames=20, t0_ms=T0_MS) -> pd.DataFrame:
    """``n_veh`` vehicles × ``n_frames`` frames; vehicle i starts at frame 2i."""
    parts = []
    for i in range(n_veh):
        f = np.arange(n_frames) + 2 * i
        t = (f - f[0]) * 0.1
        parts.append(
            pd.DataFrame(
                dict(vehicle_id=i + 1, frame_id=f, total_frames=n_frames,
                     global_time=t0_ms + 100 * f, local_x=6.0 + 12 * i,
                     local_y=np.round(50 * i + 30 * t + rng.normal(0, 0.2, n_frames), 3),
                     global_x=6042814.264, global_y=2133542.012, v_length=14.5, v_width=6.2,
                     v_class=2, v_vel=30.0, v_acc=0.25, lane_id=1 + i, preceding=0,
                     following=0, space_headway=12.5, time_headway=1.25)
            )
        )  # fmt: skip
    return pd.concat(parts, ignore_index=True)


def _write_lines(path, lines):
    path.write_text("\n".join(lines) + "\n")
    return path


# ----------------------------------------------------------------------------- real pairs


def test_read_pairs_packaged_file():
    df = read_pairs()
    assert df.shape == (47908, 22)
    assert df["pair_id"].nunique() == 100
    assert df.attrs["units"]["local_y"] == "m" and df.attrs["units"]["v_acc"] == "m/s^2"
    for c in ("vehicle_id", "frame_id", "lane_id", "preceding", "v_class"):
        assert df[c].dtype == np.int64, c
    assert set(df["lane_id"]) <= {1, 2, 3}
    steps = df.groupby("pair_id")["frame_id"].diff().dropna()
    assert (steps == 1).sum() == len(steps) - 2  # two pairs have a hole, listed in attrs
    assert df.attrs["frame_gaps"] == [
        dict(pair_id="398-390", frame_id=1719, frames_missing=86),
        dict(pair_id="1175-1167", frame_id=3407, frames_missing=60),
    ]
    assert df["local_y"].between(7.0, 503.0).all()
    assert df["v_acc"].abs().max() <= 3.41 + 1e-9


def test_read_pairs_in_feet():
    m, ft = read_pairs(), read_pairs(units="ft")
    np.testing.assert_allclose(ft["local_y"], m["local_y"] / 0.3048)
    np.testing.assert_allclose(ft["v_vel"], m["v_vel"] / 0.3048)
    np.testing.assert_allclose(ft["v_acc"].abs().max(), 11.2, atol=0.02)
    np.testing.assert_array_equal(ft["time"], m["time"])
    assert ft.attrs["units"]["v_vel"] == "ft/s"
    with pytest.raises(ValueError, match="units must be 'm' or 'ft'; got 'km'"):
        read_pairs(units="km")


# ----------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("name", ["trajectories.txt", "trajectories.txt.gz"])
def test_write_read_round_trip(tmp_path, rng, name):
    df = frame(rng)
    path = write_ngsim(df, tmp_path / name)
    if name.endswith(".gz"):
        assert path.read_bytes()[:2] == b"\x1f\x8b"
    back = read_ngsim(path, smooth=False)
    pd.testing.assert_frame_equal(back[list(COLUMNS)], df, check_dtype=True)
    assert back.attrs["format"] == "ngsim-raw-18"
    assert back.attrs["units"]["local_y"] == "ft" and back.attrs["units"]["v_vel"] == "ft/s"
    assert back.attrs["skipped"] == dict.fromkeys(SKIP_KINDS, 0)


def test_gzip_recognised_from_content_and_ngsim_layout(tmp_path, rng):
    """Real NGSIM text: padded columns, a header line, CRLF; gzip without a .gz name."""
    df = frame(rng, n_veh=2, n_frames=5)
    rows = ["  ".join(RAW_COLUMNS)]
    for r in df.itertuples(index=False):
        rows.append("".join(f"{v:>14}" for v in r) + "\r")
    path = tmp_path / "trajectories-0500-0515.txt"
    path.write_bytes(gzip.compress(("\n".join(rows) + "\n").encode()))
    back = read_ngsim(path, smooth=False)
    pd.testing.assert_frame_equal(back[list(COLUMNS)], df)


def test_sorted_by_vehicle_and_frame(tmp_path, rng):
    df = frame(rng)
    interleaved = df.sort_values(["frame_id", "vehicle_id"])  # simulator output order
    back = read_ngsim(write_ngsim(interleaved, tmp_path / "t.txt"), smooth=False)
    pd.testing.assert_frame_equal(back[list(COLUMNS)], df)


# ----------------------------------------------------------------------------- validation


def _field(line: str, i: int, value: str) -> str:
    f = line.split()
    f[i] = value
    return " ".join(f)


MALFORMED = {
    "column_count": (
        lambda L: L.__setitem__(6, " ".join(L[6].split()[:17])),
        r"bad\.txt line 7: expected 18 columns, got 17",
    ),
    "column_count_more": (
        lambda L: L.__setitem__(8, L[8] + " 1.0"),
        r"bad\.txt line 9: expected 18 columns, got 19",
    ),
    "non_numeric": (
        lambda L: L.__setitem__(4, _field(L[4], 11, "abc")),
        r"bad\.txt line 5: non-numeric value 'abc' in column v_Vel \(field 12\)",
    ),
    "nan": (
        lambda L: L.__setitem__(11, _field(L[11], 12, "NaN")),
        r"bad\.txt line 12: missing or non-finite value nan in column v_Acc \(field 13\)",
    ),
    "non_integer": (
        lambda L: L.__setitem__(2, _field(L[2], 13, "6.5")),
        r"bad\.txt line 3: non-integer value 6\.5 in column Lane_ID \(field 14\)",
    ),
    "negative": (
        lambda L: L.__setitem__(5, _field(L[5], 11, "-21.9")),
        r"bad\.txt line 6: negative value -21\.9 in column v_Vel \(field 12\); expected a "
        r"value >= 0",
    ),
    "negative_more": (
        lambda L: L.__setitem__(7, _field(L[7], 0, "-5")),
        r"bad\.txt line 8: negative value -5 in column Vehicle_ID \(field 1\)",
    ),
    "out_of_range": (
        lambda L: L.__setitem__(3, _field(L[3], 13, "0")),
        r"bad\.txt line 4: value 0 out of range in column Lane_ID \(field 14\); expected 1\.\.8 on "
        r"the freeways I-80 and US-101",
    ),
    "out_of_range_more": (
        lambda L: L.__setitem__(12, _field(L[12], 10, "9")),
        r"bad\.txt line 13: value 9 out of range in column v_Class \(field 11\); expected 1 "
        r"\(motorcycle\), 2 \(automobile\) or 3 \(truck\)",
    ),
    "frame_order": (
        lambda L: L.__setitem__(slice(9, 11), [L[10], L[9]]),
        r"bad\.txt line 11: frame 9 of vehicle 1 comes after frame 10; frames must increase",
    ),
    "duplicate": (
        lambda L: L.insert(15, L[3]),
        r"bad\.txt line 16: duplicate row for vehicle 1 frame 3 \(first at line 4\)",
    ),
}


@pytest.mark.parametrize("chunk_bytes", [97, 1 << 20])
@pytest.mark.parametrize("kind", list(MALFORMED))
def test_malformed_row_raises_with_line_number(tmp_path, rng, kind, chunk_bytes):
    lines = write_ngsim(frame(rng), tmp_path / "clean.txt").read_text().splitlines()
    mutate, message = MALFORMED[kind]
    mutate(lines)
    path = _write_lines(tmp_path / "bad.txt", lines)
    with pytest.raises(NGSIMFormatError, match=message) as err:
        read_ngsim(path, chunk_bytes=chunk_bytes)
    assert isinstance(err.value, ValueError)
    assert err.value.kind == kind.removesuffix("_more")


def test_line_numbers_count_header_and_blank_lines(tmp_path, rng):
    lines = write_ngsim(frame(rng), tmp_path / "clean.txt").read_text().splitlines()
    lines[9] = _field(lines[9], 5, "x1")
    path = _write_lines(tmp_path / "bad.txt", ["", " ".join(RAW_COLUMNS), "", *lines])
    with pytest.raises(NGSIMFormatError, match=r"bad\.txt line 13: non-numeric value 'x1'"):
        read_ngsim(path, chunk_bytes=64)


def test_lenient_mode_counts_every_kind_and_warns(tmp_path, rng):
    df = frame(rng)
    lines = write_ngsim(df, tmp_path / "clean.txt").read_text().splitlines()
    lines[4] = _field(lines[4], 11, "abc")  # vehicle 1 frame 4
    lines[6] = " ".join(lines[6].split()[:17])  # frame 6
    lines[11] = _field(lines[11], 12, "inf")  # frame 11
    lines[2] = _field(lines[2], 13, "6.5")  # frame 2
    lines[9], lines[10] = lines[10], lines[9]  # frame 9 now after frame 10
    lines[14] = _field(lines[14], 11, "-21.9")  # frame 14: negative speed
    lines[16] = _field(lines[16], 10, "9")  # frame 16: vehicle class 9
    lines[17] = _field(lines[17], 13, "0")  # frame 17: lane 0
    lines.insert(30, lines[25])  # vehicle 2: a duplicate (also backwards)
    path = _write_lines(tmp_path / "bad.txt", lines)
    with pytest.warns(NGSIMFormatWarning, match=r"bad\.txt: skipped 9 malformed rows"):
        back = read_ngsim(path, strict=False, chunk_bytes=101)
    assert back.attrs["skipped"] == dict(
        column_count=1, non_numeric=1, nan=1, non_integer=1, negative=1, out_of_range=2,
        frame_order=1, duplicate=1,
    )  # fmt: skip
    assert back.attrs["skipped_lines"]["column_count"] == [7]
    assert back.attrs["skipped_lines"]["negative"] == [15]
    assert back.attrs["skipped_lines"]["out_of_range"] == [17, 18]
    assert back.attrs["skipped_lines"]["duplicate"] == [31]
    assert len(back) == len(df) - 8  # the duplicate's original stays
    v1 = back.loc[back.vehicle_id == 1, "frame_id"].tolist()
    assert v1 == [0, 1, 3, 5, 7, 8, 10, 12, 13, 15, 18, 19]


def test_format_errors(tmp_path):
    p = _write_lines(tmp_path / "a.csv", ["1,2,3", "4,5,6"])
    with pytest.raises(ValueError, match=r"a comma-separated file needs a header row"):
        read_ngsim(p)
    hdr = CSV_HEADER.replace(",v_Acc", "")
    p = _write_lines(tmp_path / "b.csv", [hdr])
    with pytest.raises(ValueError, match=r"CSV header lacks NGSIM columns \['v_acc'\]"):
        read_ngsim(p)
    p = _write_lines(tmp_path / "c.txt", ["", "  "])
    with pytest.raises(ValueError, match=r"c\.txt: the file holds no data lines"):
        read_ngsim(p)


# ----------------------------------------------------------------------------- 25-column CSV


def _csv(path, parts, rng):
    rows = pd.concat(parts, ignore_index=True)
    for c in ("o_zone", "d_zone", "int_id", "section_id", "direction", "movement"):
        rows[c] = np.nan
    cols = [c.lower() for c in CSV_HEADER.split(",")]
    rows = rows.iloc[rng.permutation(len(rows))][cols]  # the export is not ordered
    with open(path, "w") as fh:
        fh.write(CSV_HEADER + "\n")
        rows.to_csv(fh, header=False, index=False)
    return path


def _local_ms(h, m):
    t = dt.datetime(2005, 4, 13, h, m, tzinfo=zoneinfo.ZoneInfo("America/Los_Angeles"))
    return int(t.timestamp() * 1000)


def test_csv_two_locations_and_periods_with_repeated_ids(tmp_path, rng):
    i80_a = frame(rng, t0_ms=_local_ms(16, 0)).assign(location="i-80")
    i80_b = frame(rng, t0_ms=_local_ms(17, 0)).assign(location="i-80")
    us101 = frame(rng, t0_ms=_local_ms(7, 50)).assign(location="us-101")
    path = _csv(tmp_path / "ngsim.csv", [i80_a, i80_b, us101], rng)
    df = read_ngsim(path, smooth=False)
    assert len(df) == 3 * len(i80_a) and df.attrs["format"] == "ngsim-csv"
    assert df["o_zone"].dtype == "Int64" and df["o_zone"].isna().all()
    sessions = df.attrs["sessions"]
    assert [(s["location"], s["rows"]) for s in sessions] == [
        ("i-80", 60), ("i-80", 60), ("us-101", 60)
    ]  # fmt: skip
    assert sessions[1]["frame0_local"].startswith("2005-04-13T17:00:00")
    keyed = df.groupby(["location", "session", "vehicle_id"]).size()
    assert len(keyed) == 9 and (keyed == 20).all()
    order = df[["location", "session", "vehicle_id", "frame_id"]].apply(tuple, axis=1)
    assert order.is_monotonic_increasing
    only = read_ngsim(path, location="I80", smooth=False)
    assert set(only["location"]) == {"i-80"} and len(only) == 120
    pd.testing.assert_frame_equal(
        only.loc[only.session == 1, list(COLUMNS)].reset_index(drop=True), i80_b[list(COLUMNS)]
    )
    five = read_ngsim(path, location="i-80", period=("16:55", "17:15"), smooth=False)
    assert len(five) == 60 and five["session"].eq(0).all()
    assert five.attrs["period"] == ["16:55", "17:15"]
    with pytest.raises(ValueError, match=r"location 'i-81' \(present: \['i-80', 'us-101'\]\)"):
        read_ngsim(path, location="i-81")
    with pytest.raises(ValueError, match=r"no valid rows match period \('09:00', '09:15'\)"):
        read_ngsim(path, period=("09:00", "09:15"))


def test_csv_duplicates_within_one_location(tmp_path, rng):
    part = frame(rng).assign(location="i-80")
    path = _csv(tmp_path / "dup.csv", [part, part.iloc[[5]]], rng)
    with pytest.raises(NGSIMFormatError, match=r"duplicate row for vehicle 1, session 0, "):
        read_ngsim(path)
    with pytest.warns(NGSIMFormatWarning):
        df = read_ngsim(path, strict=False, smooth=False)
    assert df.attrs["skipped"]["duplicate"] == 1 and len(df) == len(part)


@pytest.mark.parametrize(
    ("period", "message"),
    [(("17:00",), "period must be a \\(start, end\\) pair"),
     (("17:00", "25:00"), "period bound '25:00' is not a time of day"),
     (("17:00", "17:00"), "is empty: start equals end")],
)  # fmt: skip
def test_period_errors(tmp_path, rng, period, message):
    path = write_ngsim(frame(rng), tmp_path / "t.txt")
    with pytest.raises(ValueError, match=message):
        read_ngsim(path, period=period)


# ----------------------------------------------------------------------------- smoothing


def _sema_direct(x, width, dt_s=0.1):
    """Thiemann et al. eq. (1) written out, for one segment."""
    delta, n = width / dt_s, len(x)
    out = np.empty(n)
    for i in range(n):
        d = min(int(round(3 * delta)), i, n - 1 - i)
        k = np.arange(-d, d + 1)
        w = np.exp(-np.abs(k) / delta)
        out[i] = np.sum(w * x[i + k]) / w.sum()
    return out


def test_sema_matches_its_definition(rng):
    lengths = [1, 2, 7, 40, 120]
    x = rng.normal(0, 10, sum(lengths)) + np.repeat([0.0, 1e3, -50.0, 7.0, 300.0], lengths)
    pos = np.concatenate([np.arange(n) for n in lengths])
    rem = np.concatenate([np.arange(n)[::-1] for n in lengths])
    for width in (0.5, 1.0, 4.0):
        expect = np.concatenate(
            [_sema_direct(s, width) for s in np.split(x, np.cumsum(lengths)[:-1])]
        )
        np.testing.assert_allclose(_sema(x, pos, rem, width, 0.1), expect, rtol=0, atol=1e-9)


def _quadratic(a=2.0, n=80):
    df = frame(np.random.default_rng(0), n_veh=1, n_frames=n)
    t = np.arange(n) * 0.1
    return df.assign(local_y=5.0 + 20 * t + 0.5 * a * t**2), 20 + a * t


def test_savgol_is_exact_on_a_quadratic():
    df, v = _quadratic()
    out = smooth_kinematics(df, method="savgol")
    np.testing.assert_allclose(out["v_vel_smooth"], v, atol=1e-9)
    np.testing.assert_allclose(out["v_acc_smooth"], 2.0, atol=1e-8)
    assert "v_vel" in out and (out["v_vel"] == df["v_vel"]).all()  # raw kept


def test_ema_on_a_quadratic_is_exact_inside():
    """A symmetric window keeps linear functions and biases a quadratic by a constant where
    the window is full: v is exact from 3Δ_x + 1 + 3Δ_v = 16 + 30 frames off the ends."""
    df, v = _quadratic(n=200)
    out = smooth_kinematics(df, method="ema")
    np.testing.assert_allclose(out["v_vel_smooth"].to_numpy()[46:154], v[46:154], atol=1e-9)
    assert not np.allclose(out["v_vel_smooth"].to_numpy()[:46], v[:46], atol=1e-9)
    np.testing.assert_allclose(out["v_acc_smooth"].to_numpy()[50:150], 2.0, atol=0.02)


def test_smoothing_reduces_noise_and_clips(rng):
    df = frame(rng, n_veh=1, n_frames=300)
    df["local_y"] = 30 * np.arange(300) * 0.1 + rng.normal(0, 0.5, 300)
    raw_acc = np.diff(df["local_y"], 2) / 0.01
    for method in ("ema", "savgol"):
        out = smooth_kinematics(df, method=method)
        assert out["v_acc_smooth"].std() < 0.2 * raw_acc.std()
        assert abs(out["v_vel_smooth"].iloc[50:250].mean() - 30) < 0.5
    jump = df.assign(local_y=np.where(np.arange(300) < 150, 0.0, 100.0))
    out = smooth_kinematics(jump, method="savgol")
    assert out["v_acc_smooth"].abs().max() == pytest.approx(11.2)


def test_smoothing_per_vehicle_and_order_independent(rng):
    df = frame(rng)
    gap = df.loc[~((df.vehicle_id == 2) & df.frame_id.between(10, 12))]  # a hole in vehicle 2
    a = smooth_kinematics(gap)
    b = smooth_kinematics(gap.sample(frac=1.0, random_state=3)).loc[a.index]
    pd.testing.assert_frame_equal(a, b)
    alone = smooth_kinematics(gap.loc[gap.vehicle_id == 1])
    np.testing.assert_allclose(a.loc[alone.index, "v_vel_smooth"], alone["v_vel_smooth"])
    with pytest.raises(ValueError, match="method must be 'ema' or 'savgol'; got 'spline'"):
        smooth_kinematics(df, method="spline")


def test_read_ngsim_smooths_by_default(tmp_path, rng):
    df = read_ngsim(write_ngsim(frame(rng), tmp_path / "t.txt"))
    assert {"v_vel_smooth", "v_acc_smooth"} <= set(df.columns)
    assert df.attrs["units"]["v_acc_smooth"] == "ft/s^2"
    assert df["v_vel_smooth"].between(25, 35).all()


# ----------------------------------------------------------------------------- writer errors


def test_write_ngsim_errors(tmp_path, rng):
    df = frame(rng)
    with pytest.raises(ValueError, match=r"write_ngsim needs columns \['v_acc'\]"):
        write_ngsim(df.drop(columns="v_acc"), tmp_path / "x.txt")
    with pytest.raises(ValueError, match=r"column lane_id row 3 is 6\.5; need an integer"):
        write_ngsim(df.assign(lane_id=np.where(df.index == 3, 6.5, 6)), tmp_path / "x.txt")
    with pytest.raises(ValueError, match=r"column v_vel row 0 is nan; need a finite number"):
        write_ngsim(df.assign(v_vel=np.nan), tmp_path / "x.txt")


# ----------------------------------------------------------------------------- unreadable files
@pytest.mark.parametrize("cut", [0.5, 0.9, 1.0])
def test_truncated_or_corrupt_gzip_names_the_path(tmp_path, rng, cut):
    clean = write_ngsim(frame(rng, n_veh=5, n_frames=800), tmp_path / "clean.txt.gz")
    data = clean.read_bytes()
    path = tmp_path / "bad.txt.gz"
    if cut < 1:  # truncated: an interrupted download
        path.write_bytes(data[: int(len(data) * cut)])
        modes, what = (True, False), "truncated"
    else:  # a flipped byte in the deflate stream: garbage rows, then a CRC or stream error
        b = bytearray(data)
        b[len(b) // 2] ^= 0xFF
        path.write_bytes(bytes(b))
        modes, what = (False,), "(truncated|corrupt)"
        with pytest.raises(NGSIMFormatError, match=r"bad\.txt\.gz line \d+: "):
            read_ngsim(path)  # strict: whichever comes first, a garbage row or the stream
    for strict in modes:
        message = rf"bad\.txt\.gz line \d+: the gzip stream is {what}"
        with warnings.catch_warnings(), pytest.raises(NGSIMFormatError, match=message) as err:
            warnings.simplefilter("ignore", NGSIMFormatWarning)
            read_ngsim(path, strict=strict, chunk_bytes=4096)
        assert err.value.kind == "corrupt" and err.value.source == str(path)
        assert isinstance(err.value, ValueError)


def test_gzip_magic_only_and_a_directory(tmp_path):
    magic = tmp_path / "empty.gz"
    magic.write_bytes(b"\x1f\x8b")
    with pytest.raises(NGSIMFormatError, match=r"empty\.gz line 1: the gzip stream is"):
        read_ngsim(magic)
    (tmp_path / "dir.txt").mkdir()
    with pytest.raises(IsADirectoryError, match=r"dir\.txt' is a directory") as err:
        read_ngsim(tmp_path / "dir.txt")
    assert str(tmp_path) in str(err.value) and isinstance(err.value, OSError)
    with pytest.raises(FileNotFoundError, match="missing.txt"):
        read_ngsim(tmp_path / "missing.txt")


def test_arterial_lanes_are_not_held_to_the_freeway_range(tmp_path, rng):
    df = frame(rng).assign(location=np.repeat(["lankershim", "us-101", "i-80"], 20))
    df.loc[df.index < 20, "lane_id"] = 31  # a right-turn bay on Lankershim
    lines = [CSV_HEADER]
    for r in df.itertuples(index=False):
        row = [r.vehicle_id, r.frame_id, r.total_frames, r.global_time, r.local_x, r.local_y,
               r.global_x, r.global_y, r.v_length, r.v_width, r.v_class, r.v_vel, r.v_acc,
               r.lane_id, "", "", "", "", "", "", r.preceding, r.following, r.space_headway,
               r.time_headway, r.location]  # fmt: skip
        lines.append(",".join(map(str, row)))
    path = _write_lines(tmp_path / "mixed.csv", lines)
    back = read_ngsim(path, smooth=False)
    assert sorted(back.loc[back.location == "lankershim", "lane_id"].unique()) == [31]
    lines[21] = lines[21].replace(",2,30.0,", ",2,-1.5,")  # us-101: a negative speed
    lines[45] = lines[45].replace(",0.25,3,", ",0.25,9,")  # i-80: lane 9
    path = _write_lines(tmp_path / "mixed.csv", lines)
    with pytest.raises(NGSIMFormatError, match=r"line 22: negative value -1\.5 in column v_Vel"):
        read_ngsim(path)
    with pytest.warns(NGSIMFormatWarning):
        back = read_ngsim(path, strict=False, smooth=False)
    assert back.attrs["skipped"]["negative"] == 1 and back.attrs["skipped"]["out_of_range"] == 1
    assert back.attrs["skipped_lines"]["out_of_range"] == [46]
