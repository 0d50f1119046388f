import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from omslam.errors import OmslamError
from omslam.trajectory import Trajectory, format_tum, parse_tum, read_tum, write_tum

GOOD = """# comment
1.0 0 0 0 0 0 0 1
2.0,1,2,3,0,0,0,1
3.0\t1\t2\t3\t0\t0\t0.7071068\t0.7071068
"""


def test_parse_separators_and_comments():
    t = parse_tum(GOOD)
    assert len(t) == 3
    np.testing.assert_allclose(t.positions[1], [1, 2, 3])
    np.testing.assert_allclose(np.linalg.norm(t.quats, axis=1), 1)


def test_roundtrip(tmp_path, rng):
    P = np.tile(np.eye(4), (5, 1, 1))
    P[:, :3, 3] = rng.normal(size=(5, 3))
    from scipy.spatial.transform import Rotation

    P[:, :3, :3] = Rotation.random(5, random_state=1).as_matrix()
    t = Trajectory.from_poses(np.arange(5) + 0.5, P)
    write_tum(tmp_path / "t.txt", t)
    back = read_tum(tmp_path / "t.txt")
    np.testing.assert_allclose(back.poses(), P, atol=2e-6)


def test_values_that_round_to_zero_are_written_without_a_sign():
    """The first pose is the identity up to 1e-17 of either sign from one rerun to the next; the
    file must not say -0.000000 once and 0.000000 the next time."""
    signs = [
        format_tum(
            Trajectory(np.array([1.0]), np.array([[1e-17 * s, -4e-7 * s, 0.25]]), np.array([[0, 0, -1e-17 * s, 1.0]]))
        )
        for s in (1, -1)
    ]
    assert signs[0] == signs[1] and "-0.000000" not in signs[0]
    assert signs[0].splitlines()[1] == "1.000000 0.000000 0.000000 0.250000 0.000000 0.000000 0.000000 1.000000"
    negative = Trajectory(np.array([1.0]), np.array([[-6e-7, -0.5, 0.0]]), np.array([[0, 0, 0, 1.0]]))
    assert format_tum(negative).splitlines()[1].startswith("1.000000 -0.000001 -0.500000 ")  # real signs stay


def test_unsorted_is_sorted_with_note():
    t = parse_tum("2 0 0 0 0 0 0 1\n1 1 0 0 0 0 0 1\n")
    np.testing.assert_array_equal(t.stamps, [1, 2])
    np.testing.assert_array_equal(t.positions[0], [1, 0, 0])
    assert t.notes and "sorted" in t.notes[0]


@pytest.mark.parametrize(
    "text, msg",
    [
        ("", "no poses"),
        ("# only\n", "no poses"),
        ("1 0 0 0 0 0 0\n", "expected 8 values"),
        ("1 0 0 nan 0 0 0 1\n", "NaN"),
        ("1 0 0 inf 0 0 0 1\n", "NaN"),
        ("1 0 0 0 0 0 0 2\n", "quaternion norm"),
        ("1 0 0 0 0 0 0 0\n", "quaternion norm"),
        ("1 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n", "duplicate"),
        ("1 a 0 0 0 0 0 1\n", "not a number"),
    ],
)
def test_bad_trajectories(text, msg):
    with pytest.raises(OmslamError, match=msg):
        parse_tum(text, "t.txt")


def test_slightly_off_quaternion_is_renormalized():
    t = parse_tum("1 0 0 0 0 0 0 1.004\n")
    np.testing.assert_allclose(np.linalg.norm(t.quats[0]), 1.0)


def test_binary_file_is_refused(tmp_path):
    p = tmp_path / "b.txt"
    p.write_bytes(bytes(range(256)))
    with pytest.raises(OmslamError, match="b.txt"):
        read_tum(p)


@settings(max_examples=300, deadline=None, derandomize=True)  # the same examples every run, as test_data's
@given(st.text(alphabet=st.sampled_from(list("0123456789.-+eE naif#,\t\n")), max_size=300))
def test_parser_fuzz(text):
    try:
        t = parse_tum(text)
    except OmslamError:
        return
    assert len(t) > 0 and np.all(np.isfinite(t.positions))
    assert np.all(np.diff(t.stamps) > 0)
    parse_tum(format_tum(t))


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_outputs_follow_the_umask(tmp_path, umask, mode):
    """Atomic writes must not leave mkstemp's 0600: on a shared cluster others read the results."""
    import os

    from omslam.io import write_text

    old = os.umask(umask)
    try:
        write_text(tmp_path / "f.txt", "x")
    finally:
        os.umask(old)
    assert (tmp_path / "f.txt").stat().st_mode & 0o777 == mode
    assert [p.name for p in tmp_path.iterdir()] == ["f.txt"]  # no temp file left
