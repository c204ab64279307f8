"""Unit tests of the LH-VLN bookkeeping; no habitat-sim needed:

    python -m unittest discover -s tools/habitat_env -p 'test_lhvln_rules.py'
"""

import math
import os
import sys
import unittest

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
import lhvln_rules as r  # noqa: E402


class Rules(unittest.TestCase):
    def test_yaw_quaternion_round_trip(self):
        for yaw in range(-150, 181, 30):
            self.assertEqual(r.quaternion_to_yaw(r.yaw_to_quaternion(yaw)), yaw)
        w, x, y, z = r.yaw_to_quaternion(180)
        self.assertAlmostEqual(w, 1.0)
        self.assertEqual(r.wrap_yaw(210), -150)
        self.assertEqual(r.wrap_yaw(-180), 180)

    def test_start_offset_and_sensor_heights(self):
        self.assertEqual(r.official_start_position([1.0, 0.1, -2.0]), [1.0, 0.1, -1.75])
        self.assertEqual(r.sensor_height("spot"), 0.5)
        self.assertEqual(r.sensor_height("stretch"), 1.0)
        with self.assertRaises(ValueError):
            r.sensor_height("drone")

    def test_move_to_and_targets(self):
        self.assertEqual(r.parse_move_to("Move_to('vacuum_cleaner_4')"), ("vacuum cleaner", "4"))
        self.assertEqual(r.parse_move_to('Move_to("towel_12")'), ("towel", "12"))
        with self.assertRaises(ValueError):
            r.parse_move_to("Grab('towel')")
        objs = [("towel", "_4", (1, 0, 1)), ("Towel", "_5", (2, 0, 2)), ("bed", "_4", (3, 0, 3)),
                ("towel", "_4", (4, 0, 4))]
        self.assertEqual(r.target_centers(objs, "towel", "4"), [[1.0, 0.0, 1.0], [4.0, 0.0, 4.0]])
        self.assertEqual(r.target_centers(objs, "sofa", "4"), [])

    def test_distance_and_success(self):
        self.assertEqual(r.min_distance([3.0, math.inf, 0.5, None]), 0.5)
        self.assertEqual(r.min_distance([]), math.inf)
        self.assertTrue(r.is_success(0.999))
        self.assertFalse(r.is_success(1.0))

    def test_display_contrast_and_size(self):
        rgba = np.zeros((512, 512, 4), np.uint8)
        rgba[:, :256] = (100, 100, 100, 255)
        rgba[:, 256:] = (150, 150, 150, 255)
        out = r.display(rgba)
        self.assertEqual(out.shape, (366, 366, 3))
        # Contrast 1.5 about the mean (125) spreads 100/150 to 87/162 (PIL rounding).
        self.assertLess(int(out[0, 0, 0]), 100)
        self.assertGreater(int(out[0, -1, 0]), 150)

    def test_ndarray_round_trip(self):
        a = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
        m = r.ndarray_msg(a)
        self.assertEqual(m["dtype"], "|u1")
        np.testing.assert_array_equal(r.ndarray_from_msg(m), a)
        mb = {k.encode(): v for k, v in m.items()}
        np.testing.assert_array_equal(r.ndarray_from_msg(mb), a)


if __name__ == "__main__":
    unittest.main()
