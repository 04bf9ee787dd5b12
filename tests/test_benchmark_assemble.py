"""experiments/benchmark.py's assembly of BENCHMARKS.md from benchmarks/*.md and the
hand-written notes in benchmarks/notes/ (a note replaces its file, an .after note follows it,
an empty note leaves the file out, a part's GPU files come after its CPU ones)."""

from conftest import experiment_script


def test_notes_replace_follow_and_omit(tmp_path, monkeypatch):
    bm = experiment_script("benchmark")
    b = tmp_path / "benchmarks"
    (b / "notes").mkdir(parents=True)
    for stem, text in [("gps", "GPS CPU TABLE"), ("gps_gpu", "GPS GPU TABLE"), ("rig_gpu", "RIG GPU"),
                       ("rig", "RIG CPU"), ("speed", "SPEED CPU"), ("speed_pour", "POUR GENERATED"),
                       ("speed_x", "X GENERATED")]:
        (b / f"{stem}.md").write_text(text + "\n")
    (b / "notes" / "speed_pour.md").write_text("POUR BY HAND\n")
    (b / "notes" / "speed_x.md").write_text("")
    (b / "notes" / "gps.after.md").write_text("COMMENT ON THE GPS TABLE\n")
    monkeypatch.setattr(bm, "ROOT", tmp_path)
    monkeypatch.setattr(bm, "NOTES", b / "notes")
    text = bm.assemble()
    assert (tmp_path / "BENCHMARKS.md").read_text() == text
    assert "POUR BY HAND" in text and "POUR GENERATED" not in text
    assert "X GENERATED" not in text
    order = ["## Old code against new", "SPEED CPU", "POUR BY HAND", "## Rig", "RIG CPU", "RIG GPU",
             "## GPS iteration", "GPS CPU TABLE", "COMMENT ON THE GPS TABLE", "GPS GPU TABLE"]
    pos = [text.index(s) for s in order]
    assert pos == sorted(pos), list(zip(order, pos))
    assert bm.replaced_by_notes(["speed", "gps"]) == [
        "benchmarks/speed_pour.md (benchmarks/notes/speed_pour.md)",
        "benchmarks/speed_x.md (benchmarks/notes/speed_x.md)"]
