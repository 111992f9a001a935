"""OCAM2K descrambling table, Descrambler and FrameCounter (pure numpy)."""

import numpy as np
import pytest

from drivers.base import DriverError
from drivers.ocam2k import Descrambler, FrameCounter, frame_number_from_raw, load_descrambling_table

RAW_240 = 528 * 121     # uint16 pixels in a raw 240x240 frame
RAW_120 = 528 * 62      # uint16 pixels in a raw 120x120 frame


def write_table(path, table, per_line=16):
    lines = [" ".join(str(v) for v in table[i:i + per_line]) for i in range(0, len(table), per_line)]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize("shape, raw_height", [((240, 240), 121), ((120, 120), 62)])
def test_scramble_then_descramble_is_identity(doubles, tmp_path, shape, raw_height):
    table = doubles.make_table(shape, raw_height, seed=3)
    rng = np.random.default_rng(7)
    image = rng.integers(0, 16384, size=shape, dtype=np.uint16)
    raw = doubles.scramble(image, table, raw_height, frame_number=123456)
    loaded = load_descrambling_table(write_table(tmp_path / "table.txt", table), shape[0] * shape[1], 528 * raw_height)
    out = np.empty(shape, dtype=np.uint16)
    frame_number = Descrambler(loaded, shape).descramble(raw, out)
    np.testing.assert_array_equal(out, image)
    assert frame_number == 123456


def test_descramble_follows_image_i_equals_raw_table_i():
    table = np.array([10, 7, 6, 9])
    raw = np.arange(100, 112, dtype=np.uint16)
    out = np.empty((2, 2), dtype=np.uint16)
    Descrambler(table, (2, 2)).descramble(raw, out)
    np.testing.assert_array_equal(out, [[110, 107], [106, 109]])


def test_frame_number_is_int32_at_byte_offset_8():
    raw = np.zeros(16, dtype="<u2")
    raw.view(np.uint8)[8:12] = np.array([0x78, 0x56, 0x34, 0x12], dtype=np.uint8)
    assert frame_number_from_raw(raw) == 0x12345678
    raw.view(np.uint8)[8:12] = np.array([0xFF, 0xFF, 0xFF, 0xFF], dtype=np.uint8)
    assert frame_number_from_raw(raw) == -1


def test_descramble_checks_raw_and_out():
    d = Descrambler(np.array([0, 20]), (1, 2))
    with pytest.raises(ValueError, match="at least 21"):
        d.descramble(np.zeros(20, dtype=np.uint16), np.empty((1, 2), dtype=np.uint16))
    with pytest.raises(ValueError, match="shape"):
        d.descramble(np.zeros(30, dtype=np.uint16), np.empty((2, 1), dtype=np.uint16))


def test_table_must_match_the_image_size():
    with pytest.raises(ValueError, match="3 entries"):
        Descrambler(np.array([0, 1, 2]), (2, 2))


def test_table_file_with_wrong_count_names_the_file(tmp_path):
    path = write_table(tmp_path / "ocam2_120.txt", np.arange(14400))
    with pytest.raises(DriverError, match=r"ocam2_120\.txt.*14400 entries, expected 57600"):
        load_descrambling_table(path, 57600, RAW_240)


def test_table_file_with_index_out_of_range_names_the_entry(tmp_path):
    table = np.arange(14400)
    table[99] = RAW_120          # one past the last raw pixel
    path = write_table(tmp_path / "bad_range.txt", table)
    with pytest.raises(DriverError, match=rf"bad_range\.txt.*entry 99 is {RAW_120}.*0\.\.{RAW_120 - 1}"):
        load_descrambling_table(path, 14400, RAW_120)


def test_table_file_with_negative_index_is_rejected(tmp_path):
    table = np.arange(14400)
    table[5] = -3
    with pytest.raises(DriverError, match=r"entry 5 is -3"):
        load_descrambling_table(write_table(tmp_path / "neg.txt", table), 14400, RAW_120)


def test_table_file_with_non_integer_names_the_token(tmp_path):
    path = tmp_path / "text.txt"
    path.write_text("0 1 2\n3 4.5 6\n")
    with pytest.raises(DriverError, match=r"text\.txt.*entry 4 is '4\.5'"):
        load_descrambling_table(path, 7, RAW_120)


def test_missing_table_file_names_the_file(tmp_path):
    with pytest.raises(DriverError, match=r"nowhere\.txt.*cannot be read"):
        load_descrambling_table(tmp_path / "nowhere.txt", 14400, RAW_120)


def test_frame_counter_counts_gaps_as_skipped_frames():
    counter = FrameCounter()
    assert counter.update(1000) == 0     # first frame
    assert counter.update(1001) == 0
    assert counter.update(1004) == 2     # 1002 and 1003 missed
    assert counter.update(1005) == 0
    assert counter.skipped_total == 2
    assert counter.frames == 4


def test_frame_counter_handles_int32_wrap():
    counter = FrameCounter()
    counter.update(2**31 - 2)
    assert counter.update(2**31 - 1) == 0
    assert counter.update(-(2**31)) == 0         # wrap: one step
    assert counter.update(-(2**31) + 3) == 2
    assert counter.skipped_total == 2


def test_frame_counter_resyncs_on_backward_jump_and_counts_repeats():
    counter = FrameCounter()
    counter.update(5000)
    assert counter.update(5000) == 0
    assert counter.repeats == 1
    assert counter.update(3) == 0                # camera restarted
    assert counter.resyncs == 1
    assert counter.update(5) == 1
    assert counter.skipped_total == 1


def test_table_file_with_repeated_raw_pixels_is_rejected(tmp_path):
    table = np.arange(6, 6 + 14400)
    table[700] = table[30]
    with pytest.raises(DriverError, match=r"raw pixel 36 is given to image pixels 30 and 700; "
                                          r"1 entries repeat"):
        load_descrambling_table(write_table(tmp_path / "dup.txt", table), 14400, RAW_120)
    with pytest.raises(DriverError, match=r"14399 entries repeat"):
        load_descrambling_table(write_table(tmp_path / "one.txt", np.full(14400, 9)), 14400,
                                RAW_120)


def test_table_file_reading_the_frame_number_pixels_is_rejected(tmp_path):
    table = np.arange(6, 6 + 14400)
    table[12] = 5
    with pytest.raises(DriverError, match=r"entry 12 is 5, a raw pixel of the frame number"):
        load_descrambling_table(write_table(tmp_path / "hdr.txt", table), 14400, RAW_120)


def test_frame_counter_sequence_goes_on_past_the_wrap_and_never_back():
    counter = FrameCounter()
    for number in (2 ** 31 - 1, -(2 ** 31), 3, 4, 4 + 2 ** 25):
        counter.update(number)
    # 2^31 - 1, then +1 (wrap), then a restart (+1), +1, a garbled jump (+1)
    assert counter.sequence == 2 ** 31 - 1 + 4
    assert counter.resyncs == 2 and counter.skipped_total == 0
