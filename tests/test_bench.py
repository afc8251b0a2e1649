"""The benchmark writes its section of BENCHMARKS.md and leaves the others alone."""

from drake_tacto.bench import replace_section, run_benchmarks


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
    assert set(results) == {"arm_cuboid", "gripper_cylinder"}
    for r in results.values():
        assert r["bare"] > 0 and r["full"] > 0
    text = out.read_text()
    assert "| arm_cuboid |" in text and "| gripper_cylinder |" in text
