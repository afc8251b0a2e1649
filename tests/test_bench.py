"""The benchmark writes its section of BENCHMARKS.md and leaves the others alone."""

from drake_tacto import DIAGRAMS_DIR
from drake_tacto.bench import replace_section, run_benchmarks, segment_costs


def test_replace_section_keeps_other_sections(tmp_path):
    path = tmp_path / "BENCHMARKS.md"
    replace_section(path, "grasp", "grasp numbers")
    replace_section(path, "sim", "old sim numbers")
    replace_section(path, "sim", "new sim numbers")
    text = path.read_text()
    assert "grasp numbers" in text and "new sim numbers" in text
    assert "old sim numbers" not in text
    assert text.count("<!-- sim:begin -->") == 1


def test_bench_measures_every_scene(tmp_path):
    out = tmp_path / "BENCHMARKS.md"
    results = run_benchmarks(duration_s=0.05, repeats=1, out=out)
    scenes = {p.stem for p in DIAGRAMS_DIR.glob("*.yaml")}
    assert set(results) == scenes | {"arm_cuboid@1ms_bushing", "arm_cuboid@4ms_springs"}
    for r in results.values():
        assert r["bare"] > 0 and r["full"] > 0
    text = out.read_text()
    assert "| arm_cuboid | 2.5 ms, springs |" in text and "| gripper_cylinder | 1 ms, springs |" in text
    assert "| arm_cuboid (reference) | 1 ms, bushing |" in text
    assert "| arm_cuboid (reference) | 4 ms, springs |" in text
    assert "| peg_curved | 2.5 ms, springs |" in text and "| module_press | 1 ms, bushing |" in text
    assert "Where the time goes" in text and "| removed | 0.25–1.00 |" in text


def test_segment_costs_count_the_contacts():
    with_cuboid = segment_costs("arm_cuboid", sensors=False)
    without = segment_costs("arm_cuboid", sensors=False, without_object=True)
    assert [r["t1_s"] for r in with_cuboid] == [r["t1_s"] for r in without]
    # Approach: the cuboid rests on the table (one surface); nothing touches without it.
    assert with_cuboid[0]["surfaces"] == 1 and with_cuboid[0]["faces"] > 0
    assert without[0]["surfaces"] == 0 and without[0]["faces"] == 0
    # Held and lifted: both skins on the cuboid, which has left the table.
    assert with_cuboid[-1]["surfaces"] == 2
    assert all(r["wall_s"] > 0 for r in with_cuboid + without)


def test_bench_refuses_bad_options_before_measuring(tmp_path):
    import pytest

    out = tmp_path / "BENCHMARKS.md"
    with pytest.raises(ValueError, match="--repeats must be at least 1, got 0"):
        run_benchmarks(duration_s=0.05, repeats=0, out=out)
    with pytest.raises(ValueError, match="--duration must be positive and finite, got 0"):
        run_benchmarks(duration_s=0.0, repeats=1, out=out)
    assert not out.exists()
