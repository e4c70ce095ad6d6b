"""Bad input: every problem names the file, the line and what is wrong."""
import pandas as pd
import pytest

from analysis.data import read_csv_dir, validate
from analysis.pipeline import run_analysis
from analysis.synthetic import write_tables
from caristudy_common.errors import BadInput
from tests.analysis.conftest import run_cli, run_process


def write(tables, folder):
    write_tables(tables, folder)
    return folder


def error_of(tables, tmp_path) -> str:
    folder = write(tables, tmp_path / "bad")
    with pytest.raises(BadInput) as exc:
        run_analysis(validate(read_csv_dir(folder), source=str(folder)))
    return str(exc.value)


def test_valid_tables_pass(tables):
    data = validate(tables)
    assert data.methods == ("edfm", "sela", "geo1", "geo2", "deep")
    assert len(data.identities) == 12


def test_missing_column_names_file_and_column(tables, tmp_path):
    tables["rankings"] = tables["rankings"].drop(columns=["rank"])
    msg = error_of(tables, tmp_path)
    assert "rankings.csv" in msg and "missing column(s) ['rank']" in msg


def test_misnamed_column_is_reported(tables, tmp_path):
    tables["likert"] = tables["likert"].rename(columns={"score": "rating"})
    msg = error_of(tables, tmp_path)
    assert "likert.csv" in msg and "'score'" in msg and "rating" in msg


def test_columns_out_of_order(tables, tmp_path):
    cols = list(tables["participants"].columns)
    cols[1], cols[2] = cols[2], cols[1]
    tables["participants"] = tables["participants"][cols]
    assert "in this order" in error_of(tables, tmp_path)


def test_ranks_not_a_permutation_names_the_line(tables, tmp_path):
    rk = tables["rankings"]
    rk.loc[3, "rank"] = rk.loc[4, "rank"]  # rows 0-4 are trial 1 of P00001
    msg = error_of(tables, tmp_path)
    assert "rankings.csv line" in msg and "not a permutation of 1..5" in msg
    line = int(msg.split(" line ")[1].split(":")[0])
    assert line in (5, 6)  # header is line 1: rows 3 and 4 are lines 5 and 6


def test_rank_out_of_range(tables, tmp_path):
    tables["rankings"].loc[7, "rank"] = 6
    msg = error_of(tables, tmp_path)
    assert "rankings.csv line 9" in msg and "outside 1..5" in msg


def test_non_integer_rank(tables, tmp_path):
    tables["rankings"]["rank"] = tables["rankings"]["rank"].astype(object)
    tables["rankings"].loc[2, "rank"] = "best"
    msg = error_of(tables, tmp_path)
    assert "rankings.csv line 4" in msg and "'best'" in msg


def test_duplicated_answer(tables, tmp_path):
    rk = tables["rankings"]
    tables["rankings"] = pd.concat([rk, rk.iloc[[10]]], ignore_index=True)
    msg = error_of(tables, tmp_path)
    assert "duplicated answer" in msg and f"line {len(rk) + 2}" in msg and "line 12" in msg


def test_identity_ranked_twice(tables, tmp_path):
    rk = tables["rankings"]
    first = rk[(rk["participant"] == "P00001") & (rk["trial"] == 1)]["identity"].iloc[0]
    rk.loc[(rk["participant"] == "P00001") & (rk["trial"] == 2), "identity"] = first
    msg = error_of(tables, tmp_path)
    assert f"identity '{first}'" in msg and "more than one trial" in msg


def test_a_method_id_in_one_trial_only_is_a_typo(tables, tmp_path):
    # Without a datapackage.json any id is a method, but one that no trial ranks
    # beside all the others leaves no complete trial: a typo, named with its line.
    tables["rankings"].loc[5, "method"] = "picasso"
    msg = error_of(tables, tmp_path)
    assert "rankings.csv line 7" in msg and "method 'picasso' is ranked in only 1 trial" in msg


def test_a_method_that_is_not_an_id(tables, tmp_path):
    tables["rankings"]["method"] = tables["rankings"]["method"].replace("deep", "Deep!")
    msg = error_of(tables, tmp_path)
    assert "method 'Deep!' is not a valid id" in msg and "rankings.csv line" in msg


def test_unknown_statement_and_score_range(tables, tmp_path):
    t2 = {k: v.copy() for k, v in tables.items()}
    t3 = {k: v.copy() for k, v in tables.items()}
    tables["likert"].loc[0, "statement"] = "beauty"
    msg = error_of(tables, tmp_path)
    assert "likert.csv line 2" in msg and "statement 'beauty' is answered on 1 of" in msg
    # Without a data package a 12 is beyond any scale (2-11 points) ...
    t2["likert"].loc[4, "score"] = 12
    msg = error_of(t2, tmp_path)
    assert "likert.csv line 6" in msg and "score is 12, outside 1..11" in msg
    # ... and a score must be a positive integer, named with its column and line.
    t3["likert"]["score"] = t3["likert"]["score"].astype(object)
    t3["likert"].loc[3, "score"] = "2.5"
    assert "likert.csv line 5: score is 2.5, not an integer" in error_of(t3, tmp_path)
    t3["likert"].loc[3, "score"] = 0
    assert "likert.csv line 5: score is 0, outside 1..11" in error_of(t3, tmp_path)


def test_participant_missing_from_participants_csv(tables, tmp_path):
    tables["participants"] = tables["participants"].iloc[1:]
    msg = error_of(tables, tmp_path)
    assert "'P00001' is not in participants.csv" in msg


def test_bad_status_and_time(tables, tmp_path):
    t2 = {k: v.copy() for k, v in tables.items()}
    tables["participants"].loc[2, "status"] = "done"
    assert "participants.csv line 4" in error_of(tables, tmp_path)
    t2["participants"].loc[0, "started_at"] = "yesterday"
    assert "not an ISO 8601 time" in error_of(t2, tmp_path)


def test_no_participant_left_is_a_clear_error(tables, tmp_path):
    tables["participants"]["status"] = "withdrawn"
    msg = error_of(tables, tmp_path)
    assert "0 participant(s)" in msg and "8 of 8 excluded" in msg and "at least 1" in msg


def test_missing_file_and_empty_file(tables, tmp_path):
    folder = write(tables, tmp_path / "d")
    (folder / "likert.csv").unlink()
    with pytest.raises(BadInput, match="likert.csv: file not found"):
        read_csv_dir(folder)
    (folder / "likert.csv").write_text("")
    with pytest.raises(BadInput, match="likert.csv: the file is empty"):
        read_csv_dir(folder)


def test_cli_bad_input_exits_2_with_one_line(tables, tmp_path):
    tables["rankings"].loc[5, "method"] = "picasso"
    folder = write(tables, tmp_path / "bad")
    res = run_process("analyze", "--data", folder, "--out", tmp_path / "out")
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "picasso" in lines[0]
    res = run_cli("analyze", "--data", tmp_path / "nowhere", "--out", tmp_path / "out")
    assert res.returncode == 2 and "does not exist" in res.stderr
    res = run_cli("analyze", "--out", tmp_path / "out")
    assert res.returncode == 2 and "exactly one of --data DIR or --db DB" in res.stderr


def test_several_studies_need_a_choice(tables, tmp_path):
    for df in tables.values():
        df["study"] = "a"
    for key in ("rankings", "likert"):
        tables[key].loc[tables[key]["participant"] == "P00002", "study"] = "b"
    tables["participants"].loc[tables["participants"]["participant"] == "P00002", "study"] = "b"
    folder = write(tables, tmp_path / "two")
    res = run_cli("analyze", "--data", folder, "--out", tmp_path / "o", "--no-figures")
    assert res.returncode == 2 and "several studies (a, b)" in res.stderr
    res = run_cli("analyze", "--data", folder, "--out", tmp_path / "o", "--no-figures",
                  "--study", "a")
    assert res.returncode == 0, res.stderr
    assert "7 participants analysed" in res.stdout


def _leave_out(tables, identity, method):
    """As the study app's flagged = "omit": ``method`` is missing from every trial of
    ``identity``, whose other methods are ranked 1..4 in their original order."""
    rk = tables["rankings"]
    rk = rk[~((rk["identity"] == identity) & (rk["method"] == method))].copy()
    trial = rk["identity"] == identity
    rk.loc[trial, "rank"] = rk[trial].groupby("participant")["rank"].rank(method="first").astype(int)
    tables["rankings"] = rk.reset_index(drop=True)
    return tables


def test_trials_with_a_flagged_image_left_out_are_set_aside(tables):
    n = tables["participants"]["participant"].nunique()
    data = validate(_leave_out(tables, "id03", "sela"))
    assert data.partial_trials == n
    assert "id03" not in set(data.rankings["identity"]) and len(data.identities) == 11
    result = run_analysis(data)
    assert result.stats["partial_trials"] == n and len(result.stats["by_identity"]) == 11
    assert any("flagged images" in note for note in result.stats["notes"])


def test_a_trial_ranking_one_method_is_refused(tables, tmp_path):
    for m in ("edfm", "sela", "geo1", "geo2"):
        tables = _leave_out(tables, "id03", m)
    msg = error_of(tables, tmp_path)
    assert "ranks 1 methods, expected 5" in msg and "at least 2" in msg
