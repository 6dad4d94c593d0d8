"""The ctypes mirror of runtime/ipc/src/protocol.rs: sizes, names, fingerprint."""

import ctypes
import os
import unittest

from fgrl_client import protocol as p

#: LAYOUT_FINGERPRINT of protocol.rs for PROTOCOL_VERSION 2 (the Rust test
#: runtime/tests/python_sim.rs also hands the live value in FGRL_EXPECT_FINGERPRINT).
RUST_LAYOUT_FINGERPRINT = 0xC45728DDA964EC06
RUST_PROTOCOL_VERSION = 3


class Sizes(unittest.TestCase):
    def test_sizes_and_alignments_are_the_rust_ones(self):
        want = {
            p.ParamsHeader: 104,
            p.EpisodeTag: 24,
            p.SlotCommand: 40,
            p.SlotReport: 48,
            p.ObsHeader: 40 + 48 * p.MAX_SLOTS,
            p.ActHeader: 64 + 40 * p.MAX_SLOTS,
            p.ReturnsHeader: 64,
            p.EpisodeReturn: 48 + 8 * p.MAX_LEVELS,
            p.JoinRequest: 64 + 2 * p.NAME_LEN,
            p.JoinReply: 48,
        }
        for t, size in want.items():
            self.assertEqual(ctypes.sizeof(t), size, t.__name__)
            self.assertEqual(ctypes.alignment(t), 8, t.__name__)
        self.assertEqual(ctypes.sizeof(p.JoinRequest), 192)
        self.assertEqual(ctypes.sizeof(p.ObsHeader), 3112)
        self.assertEqual(ctypes.sizeof(p.ActHeader), 2624)

    def test_field_offsets_have_no_hidden_padding(self):
        # A few offsets spelled out (the fingerprint covers all of them).
        self.assertEqual(p.ObsHeader.slots.offset, 40)
        self.assertEqual(p.ActHeader.slots.offset, 64)
        self.assertEqual(p.ActHeader.control.offset, 48)
        self.assertEqual(p.JoinRequest.name.offset, 64)
        self.assertEqual(p.JoinRequest.morphology.offset, 128)
        self.assertEqual(p.SlotReport.tag.offset, 24)
        self.assertEqual(p.SlotCommand.tag.offset, 16)
        self.assertEqual(p.EpisodeReturn.returns.offset, 48)

    def test_type_names_are_the_explicit_rust_ones(self):
        import iceoryx2 as iox2

        for t in p.FINGERPRINT_TYPES:
            self.assertEqual(iox2.get_type_name(t), f"fgrl.{t.__name__}")
        # Payload elements: Rust's core::any::type_name of f32 / u32 / u8.
        self.assertEqual(iox2.get_type_name(ctypes.c_float), "f32")
        self.assertEqual(iox2.get_type_name(ctypes.c_uint32), "u32")
        self.assertEqual(iox2.get_type_name(ctypes.c_uint8), "u8")

    def test_constants(self):
        self.assertEqual(p.PROTOCOL_VERSION, RUST_PROTOCOL_VERSION)
        self.assertEqual((p.MAX_LEVELS, p.MAX_SLOTS, p.NAME_LEN, p.JOIN_PORTS), (8, 64, 64, 80))
        self.assertEqual(p.ANY_SEAT, 2**32 - 1)


class Fingerprint(unittest.TestCase):
    def test_computed_fingerprint_is_the_rust_constant(self):
        self.assertEqual(p.LAYOUT_FINGERPRINT, RUST_LAYOUT_FINGERPRINT, hex(p.LAYOUT_FINGERPRINT))
        self.assertEqual(p.layout_fingerprint(), RUST_LAYOUT_FINGERPRINT)

    @unittest.skipUnless(os.environ.get("FGRL_EXPECT_FINGERPRINT"), "set by runtime/tests/python_sim.rs")
    def test_fingerprint_of_the_rust_build_at_hand(self):
        self.assertEqual(p.LAYOUT_FINGERPRINT, int(os.environ["FGRL_EXPECT_FINGERPRINT"], 0))
        self.assertEqual(p.PROTOCOL_VERSION, int(os.environ["FGRL_EXPECT_PROTOCOL_VERSION"]))

    def test_any_layout_change_changes_it(self):
        class Moved(ctypes.Structure):  # JoinReply with two fields swapped
            _fields_ = [(n, t) for n, t in p.JoinReply._fields_]
            _fields_[5], _fields_[6] = _fields_[6], _fields_[5]

        layout = list(p.FINGERPRINT_LAYOUT)
        layout[-1] = (Moved, layout[-1][1])
        self.assertNotEqual(p.layout_fingerprint(layout=layout), p.LAYOUT_FINGERPRINT)
        self.assertNotEqual(p.layout_fingerprint(version=p.PROTOCOL_VERSION + 1), p.LAYOUT_FINGERPRINT)

    def test_fnv1a(self):
        self.assertEqual(p.fnv1a([]), 0xCBF29CE484222325)
        # FNV-1a of the 8 bytes 00..00 (a zero word).
        h = 0xCBF29CE484222325
        for _ in range(8):
            h = (h * 0x100000001B3) % 2**64
        self.assertEqual(p.fnv1a([0]), h)


class Helpers(unittest.TestCase):
    def test_names_round_trip_and_cut_at_a_character(self):
        r = p.JoinRequest()
        p.put_name(r.morphology, "walker_7_main")
        self.assertEqual(p.get_name(r.morphology), "walker_7_main")
        p.put_name(r.name, "é" * 40)  # 80 bytes: cut to 32 characters, never half of one
        self.assertEqual(p.get_name(r.name), "é" * 32)
        p.put_name(r.name, "x" * 64)
        self.assertEqual(p.get_name(r.name), "x" * 64)

    def test_session_channel_and_run_ids(self):
        self.assertEqual(p.session_channel(3, 0xAB, "obs"), "sim3/00000000000000ab/obs")
        p.check_run_id("walker-fgnn-12_3")
        for bad in ("", "a b", "x" * 49, "a/b", "é"):
            with self.assertRaises(ValueError):
                p.check_run_id(bad)


if __name__ == "__main__":
    unittest.main()
