"""experiments/make_results.py --update docs: RESULTS.md's status and studies replaced by
docs/status.md and docs/study.md, every other part kept byte for byte."""

import pytest

from conftest import experiment_script


def test_update_docs_replaces_only_the_status_and_the_studies(tmp_path, monkeypatch):
    mr = experiment_script("make_results")
    monkeypatch.chdir(tmp_path)
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "status.md").write_text("## Where GPS stands\n\nNEW STATUS ![f](figures/a.png)\n")
    (tmp_path / "docs" / "study.md").write_text(f"{mr.STUDY_HEAD}\n\nNEW STUDY\n")
    old = ("# Results\n\nOLD STATUS\n\n" + mr.OLD_DEFAULTS_HEAD + "\n\nTHE OLD RUNS\n\n" + mr.STUDY_HEAD
           + "\n\nOLD STUDY\n\n## Baselines\n\nTHE BASELINES\n\n## Figures\n\nTHE FIGURES\n")
    (tmp_path / "RESULTS.md").write_text(old)
    text = mr.update(tmp_path / "RESULTS.md", ["docs"], 0)
    assert text == (tmp_path / "RESULTS.md").read_text()
    assert text == ("# Results\n\n## Where GPS stands\n\nNEW STATUS ![f](docs/figures/a.png)\n\n"
                    + mr.OLD_DEFAULTS_HEAD + "\n\nTHE OLD RUNS\n\n" + mr.STUDY_HEAD
                    + "\n\nNEW STUDY\n\n## Baselines\n\nTHE BASELINES\n\n## Figures\n\nTHE FIGURES\n")
    (tmp_path / "docs" / "study.md").write_text("## Something else\n")
    with pytest.raises(ValueError, match="must begin with"):
        mr.update(tmp_path / "RESULTS.md", ["docs"], 0)
    with pytest.raises(ValueError, match="comes before"):
        mr.replace_section("B\nA\n", "A", "B", "x")
