"""`prefstudy fit-teacher --study SLUG`: the study is released by `prefstudy release` into a temporary directory (the
dispatcher runs the server's command; the trainer never imports the server) and fitted; SQLite and PostgreSQL."""

from __future__ import annotations

import json

from tests.server.test_release import cli_env, make_study  # noqa: F401  (cli_env is a fixture)


def test_fit_teacher_of_a_study(client, app, cli_env, tmp_path, capsys):  # noqa: F811
    from prefstudy.cli import main

    make_study(client)  # two participants: left, right, equal; can't tell, and a pair without segments
    out = tmp_path / "teacher.json"
    assert main(["fit-teacher", "--study", "demo", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    doc = json.loads(out.read_text())
    assert doc["source"] == "study demo (its release)" and doc["left_out_without_rewards"] == 1
    counts = sorted((v["n_labels"], v["n_skip"], v["n_equal"]) for v in doc["participants"].values())
    assert counts == [(1, 1, 0), (3, 0, 1)]
    assert all(k.startswith("p-") and "PID" not in k for k in doc["participants"])  # salted hashes only
    assert doc["all"]["n_labels"] == 4 and "all" in text
    # an unknown study: the release's error, a non-zero exit, no teacher file
    bad = tmp_path / "nope.json"
    assert main(["fit-teacher", "--study", "nope", "--out", str(bad)]) != 0
    err = capsys.readouterr().err
    assert "nope" in err and "prefstudy fit-teacher: error: the release of study 'nope' failed" in err
    assert not bad.exists()
    assert main(["fit-teacher", "--study", "demo", "--release", str(tmp_path)]) == 2
    assert "not both" in capsys.readouterr().err
