"""``caristudy analyze``, ``caristudy power`` and ``caristudy simulate``.

Every user error raises :class:`caristudy_common.errors.BadInput` (exit code 2 with a
one-line message); see docs/analysis.md for examples.
"""
from __future__ import annotations

import json
from pathlib import Path

import click

from analysis.constants import ALPHA, METHODS, N_IDENTITIES
from caristudy_common.errors import BadInput


def _rules(exclusions, keep_status, min_trial_ms, min_duration_s):
    from analysis.exclusions import ExclusionRules
    base = ExclusionRules.from_toml(exclusions) if exclusions else ExclusionRules()
    kw = {}
    if keep_status:
        kw["statuses"] = tuple(keep_status)
    if min_trial_ms is not None:
        kw["min_median_trial_ms"] = min_trial_ms
    if min_duration_s is not None:
        kw["min_duration_s"] = min_duration_s
    if not kw:
        return base
    import dataclasses
    return dataclasses.replace(base, **kw)


@click.command()
@click.option("--data", "data_dir", type=click.Path(file_okay=False, path_type=Path),
              help="Folder with rankings.csv, likert.csv, participants.csv (caristudy export).")
@click.option("--db", help="Study database: SQLAlchemy URL or SQLite file (completed participants).")
@click.option("--out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Output folder: stats.json, report.html, figures/, tables/.")
@click.option("--study", help="Study slug, when the data hold several studies.")
@click.option("--exclusions", type=click.Path(dir_okay=False, path_type=Path),
              help="TOML file with an [exclusions] table (statuses, min_median_trial_ms, "
                   "min_duration_s, attention_columns, min_retest_tau).")
@click.option("--keep-status", multiple=True,
              help="Participant status to include (repeatable; default: completed).")
@click.option("--min-trial-ms", type=float, help="Exclude speeders: median ranking time below this.")
@click.option("--min-duration-s", type=float, help="Exclude speeders: total duration below this.")
@click.option("--alpha", type=float, default=ALPHA, show_default=True,
              help="Significance level for counting identities and participants.")
@click.option("--no-figures", is_flag=True, help="Skip the PNG figures (faster).")
@click.option("--paper", is_flag=True,
              help="Paper mode: the report calls post-hoc pairs significant on the uncorrected "
                   "p, as the paper does (default: Holm's p; stats.json holds both), and adds "
                   "the replication table (and the paper's labels) to any design.")
@click.option("--version", "version_text", metavar="N|N,M|all",
              help="Study version(s) to analyse (default: the latest present); versions are "
                   "pooled only when their designs agree but for texts.")
@click.option("--include-pilot", is_flag=True,
              help="Keep pilot participants (participants.csv pilot = true; default: left out).")
@click.option("--condition", help="Analyse only this between-subject condition's participants "
                                   "(default: each condition, pooled and compared).")
@click.option("--pairwise-bootstrap", type=click.IntRange(0, 100000), default=200,
              show_default=True,
              help="Bootstrap samples of the pairwise JOD intervals (pairwise.csv; 0: none).")
def analyze(data_dir, db, out, study, exclusions, keep_status, min_trial_ms, min_duration_s, alpha,
            no_figures, paper, version_text, include_pilot, condition, pairwise_bootstrap=200):
    """Reproduce the paper's section 5.4 statistics from a study's answers.

    Writes OUT/stats.json, a self-contained OUT/report.html, OUT/figures/*.png
    and OUT/tables/*.csv.  The methods, statements and scale come from
    DIR/datapackage.json when there is one, else from the CSVs.  For the
    paper's design (or with --paper) a replication table puts the paper's
    published values beside this study's.
    """
    from analysis.pipeline import run_analysis, write_outputs
    from caristudy.wiring import load_answers
    if not 0 < alpha < 1:
        raise BadInput(f"--alpha must be in (0, 1), got {alpha}")
    rules = _rules(exclusions, keep_status, min_trial_ms, min_duration_s)
    from caristudy.wiring import load_pairwise
    pairwise = load_pairwise(data_dir=data_dir, db=db, study=study)  # issue #34
    if pairwise is not None and _no_rankings(data_dir, db, study):
        from analysis.pairwise_section import analyze_pairwise_only
        st = analyze_pairwise_only(pairwise[0], pairwise[1], out, methods=pairwise[2],
                                   figures=not no_figures, source=str(data_dir or db),
                                   bootstrap=pairwise_bootstrap)
        jod = st["pairwise"]["jod"]
        click.echo(f"{st['n_participants']} participants' pairwise answers scaled (JOD): "
                   + ", ".join(f"{m} {v:.2f}" for m, v in jod.items() if v is not None))
        click.echo(f"wrote {out}/stats.json and {out}/report.html")
        return
    from analysis.versions import parse_version
    data = load_answers(data_dir=data_dir, db=db, study=study,
                        version=parse_version(version_text), include_pilot=include_pilot,
                        condition=condition)
    result = run_analysis(data, rules, alpha=alpha, paper=paper)
    if pairwise is not None:
        from analysis.pairwise_section import attach
        attach(result, *pairwise, rankings=data.rankings, bootstrap=pairwise_bootstrap)
    paths = write_outputs(result, out, figures=not no_figures)
    st = result.stats
    f = st["average_rank"]["friedman"]
    from analysis.report import fmt_p
    click.echo(f"{st['n_participants']} participants analysed "
               f"({st['exclusions']['n_excluded']} excluded); average ranks: "
               f"Friedman chi2({f['df']}) = {f['chi2']:.2f}, {fmt_p(f['p'])}"
               if f["chi2"] is not None else
               f"{st['n_participants']} participants analysed; average-rank Friedman undefined")
    if "skipped" in st["replication"]:
        click.echo("no replication table: the design is not the paper's (--paper adds it)")
    else:
        rep = st["replication"]["summary"]
        click.echo(f"replication of the paper's section 5.4: {rep['same']} claim(s) the same, "
                   f"{rep['differs']} different, {rep['not testable']} not testable"
                   f"{' (paper mode: post-hoc calls on uncorrected p)' if paper else ''}")
    if "conditions" in st:
        click.echo(_conditions_line(st["conditions"]))
    click.echo(f"wrote {paths['stats']} and {paths['report']}")


def _conditions_line(c: dict) -> str:
    """ "2 conditions (shaded 20, sketch 20) compared on 3 shared method(s)" """
    sizes = ", ".join(f"{name} {n}" for name, n in c["n"].items())
    return (f"{len(c['names'])} conditions ({sizes}) compared on "
            f"{len(c['comparison']['methods'])} shared method(s)")


def _no_rankings(data_dir, db, study) -> bool:
    """Whether the study's Part 1 left no ranking rows (a pairwise study)."""
    import pandas as pd
    if data_dir is not None:
        from pathlib import Path
        path = Path(data_dir) / "rankings.csv"
        return not path.is_file() or len(pd.read_csv(path, nrows=1)) == 0
    from study_app.export import load_tables
    return len(load_tables(str(db), include_all=False, study=study)["rankings"]) == 0


def _jod_scores(model, methods) -> dict:
    """A preference model's worths as Thurstone scores: ln(worth) / ln 3 JOD (a
    Bradley-Terry pair 3:1 = 75 % = 1 JOD)."""
    import math
    return {m: math.log(model.worth.get(m, 1.0)) / math.log(3.0) for m in methods}


def _simulate_pairwise(out, participants, seed, model, methods, identities, pairs):
    """``caristudy simulate --out DIR --task pairwise``."""
    from analysis.pairwise_sim import simulate_pairwise, write_pairwise_tables
    if out is None:
        raise BadInput("--task pairwise goes with --out (with --url the study file decides)")
    scores = _jod_scores(model, methods)
    tables = simulate_pairwise(scores, participants, identities or 12, pairs,
                               bias_sd=model.participant_sd, seed=seed)
    paths = write_pairwise_tables(tables, out)
    click.echo(json.dumps({"out": str(out), "task": "pairwise", "participants": participants,
                           "seed": seed, "scores_jod": scores,
                           "answers": len(tables["pairwise"]),
                           "files": [str(p) for p in paths.values()]}, indent=1))


def _parse_sizes(text: str) -> list:
    try:
        sizes = [int(s) for s in text.replace(" ", "").split(",") if s]
    except ValueError:
        raise BadInput(f"--participants must be a comma-separated list of integers, got {text!r}") from None
    if not sizes or min(sizes) < 2:
        raise BadInput(f"--participants needs sizes of at least 2, got {text!r}")
    return sizes


def _parse_effect(text: str, methods=METHODS) -> dict:
    """ "edfm=1.5,sela=0.8" -> worths (others 1); "none" -> no preference."""
    if text.strip().lower() in ("none", "null", "0"):
        return {}
    worth = {}
    for part in text.split(","):
        if "=" not in part:
            raise BadInput(f"--effect must look like METHOD=WORTH[,METHOD=WORTH...] (worths "
                           f"relative to 1), got {text!r}")
        m, v = (s.strip() for s in part.split("=", 1))
        if m not in methods:
            raise BadInput(f"--effect: unknown method {m!r} (methods: {', '.join(methods)}; "
                           f"--methods gives a study's own)")
        try:
            worth[m] = float(v)
        except ValueError:
            raise BadInput(f"--effect: worth of {m} must be a number, got {v!r}") from None
    return worth


def _model(prefer, strength, model_file, participant_sd, methods=METHODS,
           statements=None, points=None):
    """The simulator's preference model; ``points`` None: the model file's, else 5."""
    import dataclasses

    from analysis.constants import STATEMENTS
    from analysis.preference import PreferenceModel
    statements = STATEMENTS if statements is None else statements
    if prefer and model_file:
        raise BadInput("give either --prefer or --model, not both")
    if model_file:
        model = PreferenceModel.from_toml(model_file)
        if points is not None and points != model.points:
            raise BadInput(f"--points {points} differs from the model file's points "
                           f"{model.points} ({model_file})")
    elif prefer:
        if prefer not in methods:
            raise BadInput(f"--prefer: unknown method {prefer!r} (methods: {', '.join(methods)})")
        model = PreferenceModel.planted(prefer, strength, methods=methods, statements=statements,
                                        points=5 if points is None else points)
    else:
        model = PreferenceModel.uniform(methods)
        if points is not None:
            model = dataclasses.replace(model, points=points)
    if participant_sd is not None:
        model = dataclasses.replace(model, participant_sd=participant_sd)
    return model


def _id_list(text: str, option: str, what: str, lo: int, hi: int) -> tuple:
    """ "a,b=Label B" -> ((a, b), {b: "Label B"}): ids (checked, distinct) and given names."""
    from caristudy_common.contract import check_id
    ids, names = [], {}
    parts = [] if text.strip().lower() == "none" else [p.strip() for p in text.split(",")]
    for part in parts:
        key, _, name = part.partition("=")
        key = key.strip()
        try:
            check_id(key, f"{option}: {what} id")
        except ValueError as exc:
            raise BadInput(str(exc)) from None
        if key in ids:
            raise BadInput(f"{option}: {what} {key!r} is given twice")
        ids.append(key)
        if name.strip():
            names[key] = name.strip()
    if not lo <= len(ids) <= hi:
        raise BadInput(f"{option}: {len(ids)} {what}(s) given; a study has {lo} to {hi}")
    return tuple(ids), names


@click.command()
@click.option("--from-data", "from_data", type=click.Path(file_okay=False, path_type=Path),
              help="Fit the ranking model to a study's export CSVs (pilot data).")
@click.option("--from-db", "from_db", help="Fit the ranking model to a study database.")
@click.option("--effect", help="Worths relative to 1, e.g. 'edfm=1.5' or 'edfm=1.3,sela=0.8' "
                               "('none': no preference, gives the false-positive rate).")
@click.option("--model", "model_file", type=click.Path(dir_okay=False, path_type=Path),
              help="Preference model TOML file ([worth], participant_sd, ...).")
@click.option("--participants", "sizes", default="20,50,100,200", show_default=True,
              help="Study sizes, comma-separated.")
@click.option("--sims", type=int, default=1000, show_default=True,
              help="Simulated studies per size.")
@click.option("--alpha", type=float, default=ALPHA, show_default=True)
@click.option("--target", type=float, default=0.8, show_default=True,
              help="Power to reach; the smallest size reaching it is reported.")
@click.option("--participant-sd", type=float,
              help="Spread of individual tastes (log-worth SD) for --effect (default 0.3).")
@click.option("--identities", type=int, default=N_IDENTITIES, show_default=True,
              help="Ranking trials per participant.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path),
              help="Also write the power table (.csv or .json).")
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of a table.")
@click.option("--paper", is_flag=True,
              help="Against the paper: participants a replication needs on each of the paper's "
                   "tests, from its published statistics (analytic, no simulation).")
@click.option("--methods", "methods_text", default=None, metavar="ID,...",
              help="With --effect or --model: the study's methods (2-8 ids; default the "
                   "paper's five).")
@click.option("--task", type=click.Choice(["ranking", "pairwise"]), default="ranking",
              show_default=True,
              help="pairwise: power of a pairwise (2AFC) design to show each method apart "
                   "from the best (binomial test of their direct comparisons and the JOD "
                   "order), with --effect (score = ln(worth) / ln 3 JOD).")
@click.option("--pairs", type=int, default=None,
              help="With --task pairwise: answers per participant (default: every pair of "
                   "every identity).")
def power(from_data, from_db, effect, model_file, sizes, sims, alpha, target, participant_sd,
          identities, seed, out, as_json, paper, methods_text, task="ranking", pairs=None):
    """Power of the average-rank Friedman test, by simulating studies.

    The ranking model is fitted to pilot data (--from-data / --from-db) or
    specified (--effect or --model).  Prints, per study size, the probability
    that the test is significant, and the smallest size reaching --target.
    With --paper: for each test the paper publishes, the participants a
    replication needs to reach --target if the paper's observed effect is true.
    """
    if task == "pairwise":
        return _pairwise_power(effect, sizes, sims, alpha, target, participant_sd, identities,
                               seed, out, as_json, methods_text, pairs)
    from analysis.power import power_curve, smallest_sufficient
    chosen = [x for x in (from_data, from_db, effect, model_file) if x is not None]
    if paper:
        if chosen:
            raise BadInput("--paper takes the paper's published statistics: give none of "
                           "--from-data, --from-db, --effect, --model with it")
        _paper_power(alpha, target, out, as_json)
        return
    if len(chosen) != 1:
        raise BadInput("give exactly one of --from-data DIR, --from-db DB, --effect SPEC, "
                       "--model FILE, or --paper")
    if sims < 1 or identities < 1:
        raise BadInput("--sims and --identities must be positive")
    if not 0 < target <= 1:
        raise BadInput(f"--target must be in (0, 1], got {target}")
    n_sizes = _parse_sizes(sizes)
    model, methods, source = _power_model(from_data, from_db, effect, model_file,
                                          participant_sd, methods_text, seed)
    curve = power_curve(model, n_sizes, n_sims=sims, alpha=alpha, seed=seed,
                        n_identities=identities, methods=methods, progress=not as_json)
    need = smallest_sufficient(curve, target)
    summary = {"model": model.to_mapping(), "source": source, "alpha": alpha, "target": target,
               "identities": identities, "power": curve.to_dict(orient="records"),
               "smallest_sufficient": need}
    if out is not None:
        _write_power(out, summary, curve)
    if as_json:
        click.echo(json.dumps(summary, indent=1))
        return
    _echo_power(model, methods, source, curve, alpha, sims, target, need)


def _power_model(from_data, from_db, effect, model_file, participant_sd, methods_text, seed):
    """(ranking model, its methods, where it comes from) for `caristudy power`: fitted
    to pilot data, or from --effect or --model (with --methods, a study's own)."""
    from analysis.power import fit_model
    from analysis.preference import PreferenceModel
    from caristudy_common.contract import MAX_STUDY_METHODS, MIN_STUDY_METHODS
    if methods_text is not None and (from_data is not None or from_db is not None):
        raise BadInput("--methods goes with --effect or --model (pilot data have their own)")
    own = list(METHODS) if methods_text is None else list(_id_list(
        methods_text, "--methods", "method", MIN_STUDY_METHODS, MAX_STUDY_METHODS)[0])
    if from_data is not None or from_db is not None:
        from analysis.exclusions import apply_exclusions
        from caristudy.wiring import load_answers
        data, _, _ = apply_exclusions(load_answers(data_dir=from_data, db=from_db))
        if data.rankings["participant"].nunique() < 2:
            raise BadInput("the pilot data need at least 2 participants with complete answers")
        model = fit_model(data, seed=seed)
        methods = list(data.methods)
        source = f"fitted to {from_data or from_db}"
    elif effect is not None:
        worth = {m: 1.0 for m in own}
        worth.update(_parse_effect(effect, own))
        model = PreferenceModel(worth=worth, participant_sd=0.3 if participant_sd is None
                                else participant_sd)
        methods = own
        source = f"effect {effect}"
    else:
        model = PreferenceModel.from_toml(model_file)
        methods = own
        source = f"model {model_file}"
    if participant_sd is not None and effect is None:
        import dataclasses
        model = dataclasses.replace(model, participant_sd=participant_sd)
    return model, methods, source


def _write_power(out: Path, summary: dict, curve) -> None:
    """--out: the summary as JSON (a .json file), else the power table as CSV."""
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix.lower() == ".json":
        out.write_text(json.dumps(summary, indent=1) + "\n", encoding="utf-8")
    else:
        curve.to_csv(out, index=False)


def _echo_power(model, methods, source, curve, alpha, sims, target, need) -> None:
    """The power table of `caristudy power` and what it means."""
    w = ", ".join(f"{m} {v:.3g}" for m, v in model.worth.items())
    click.echo(f"ranking model ({source}): worths {w}; participant_sd {model.participant_sd:.2f}")
    click.echo(f"power of the Friedman test on average ranks (alpha = {alpha}, {sims} studies per size):")
    click.echo(f"{'participants':>12}  {'power':>6}  95% CI")
    for r in curve.itertuples():
        click.echo(f"{r.participants:>12}  {r.power:6.3f}  [{r.ci_low:.3f}, {r.ci_high:.3f}]")
    if len(set(model.worth.get(m, 1.0) for m in methods)) == 1:
        click.echo("no effect in this model: the 'power' is the false-positive rate (about alpha)")
    elif need is None:
        click.echo(f"none of these sizes reaches power {target}: try larger ones")
    else:
        click.echo(f"smallest size with power >= {target}: {need} participants")


def _paper_power(alpha, target, out, as_json):
    """`caristudy power --paper`: the table of analysis.power.paper_power."""
    from analysis.power import paper_power
    if not 0 < target < 1:
        raise BadInput(f"--target must be in (0, 1) with --paper, got {target}")
    if not 0 < alpha < 1:
        raise BadInput(f"--alpha must be in (0, 1), got {alpha}")
    rows = paper_power(target=target, alpha=alpha)
    summary = {"source": "Olivier et al. (2021), section 5.4 (n = 49)", "alpha": alpha,
               "target": target, "tests": rows}
    if out is not None:
        import pandas as pd
        out.parent.mkdir(parents=True, exist_ok=True)
        if out.suffix.lower() == ".json":
            out.write_text(json.dumps(summary, indent=1) + "\n", encoding="utf-8")
        else:
            pd.DataFrame(rows).to_csv(out, index=False)
    if as_json:
        click.echo(json.dumps(summary, indent=1))
        return
    click.echo(f"participants for power {target} (alpha = {alpha}) if the paper's observed "
               f"effects (section 5.4, 49 participants) are the true ones:")
    click.echo(f"{'test':<40} {'effect':<28} {'n':>7} {'plug-in':>8}  power at 49")
    for r in rows:
        if r["effect"] is None:
            click.echo(f"{r['test']:<40} not computable: {r['reason']}")
            continue
        eff = f"{r['effect_name']} {r['effect']:.3f}"
        n = "-" if r["n_needed"] is None else str(r["n_needed"])
        n_plug = "-" if r["n_needed_plugin"] is None else str(r["n_needed_plugin"])
        click.echo(f"{r['test']:<40} {eff:<28} {n:>7} {n_plug:>8}  {r['power_at_paper_n']:.2f}")
    click.echo("n: noncentrality estimated as statistic - df (method of moments); plug-in: the "
               "statistic itself (observed power, biased upwards)")


@click.command()
@click.option("--url", help="Drive the live study server at URL with simulated participants.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path),
              help="Write synthetic export CSVs into this folder instead.")
@click.option("--participants", type=int, required=True, help="Number of simulated participants.")
@click.option("--concurrency", type=int, default=8, show_default=True,
              help="Participants in flight at once (--url only).")
@click.option("--arrival-rate", type=float, default=None,
              help="Open loop (--url only): participants arrive at this many per second "
                   "(Poisson), however many are in flight; --concurrency is then unused.")
@click.option("--think", default=None, metavar="MIN-MAX",
              help="Seconds each participant thinks before answering a page, drawn "
                   "uniformly (--url only), e.g. 1.5-4.5.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--prefer", help="Planted preference: this method is preferred ...")
@click.option("--strength", type=float, default=2.0, show_default=True,
              help="... with this worth ratio over the others (Plackett-Luce).")
@click.option("--model", "model_file", type=click.Path(dir_okay=False, path_type=Path),
              help="Preference model TOML file (worth, likert_mean, participant_sd, likert_sd).")
@click.option("--participant-sd", type=float, help="Spread of individual tastes (log-worth SD).")
@click.option("--stimuli", type=click.Path(file_okay=False, path_type=Path),
              help="--url with a preference: the stimulus folder whose manifest.csv tells "
                   "which method each image shows (the server never does).")
@click.option("--instance", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="--url with a preference: the server's instance folder (its blinding key "
                   "names the images; default: $CARISTUDY_INSTANCE or the app's instance folder, "
                   "as for caristudy serve).")
@click.option("--methods", "methods_text", default=None, metavar="ID[=LABEL],...",
              help="--out: the study's methods in order (2-8 ids, a label after '='; default "
                   "the paper's five).")
@click.option("--statements", "statements_text", default=None, metavar="ID[=TEXT],...",
              help="--out: the Likert statements (0-10 ids, the wording after '='; 'none' for "
                   "none; default the paper's three).")
@click.option("--points", type=int, default=None,
              help="--out: points of the Likert scale (2-11; default 5, the paper's).")
@click.option("--task", type=click.Choice(["ranking", "pairwise"]), default="ranking",
              show_default=True,
              help="With --out: Part 1's task. pairwise writes pairwise.csv (2AFC answers, "
                   "Thurstone Case V from the model's worths: score = ln(worth) / ln 3 JOD) "
                   "and no ranking or Likert rows. With --url the study file decides.")
@click.option("--pairs", type=int, default=None,
              help="With --task pairwise: answers per participant, a random sample of the "
                   "pairs (default: every pair of every identity).")
@click.option("--identities", type=int, default=None,
              help="--out: identities, one ranking trial each (default 12, the paper's).")
def simulate(url, out, participants, concurrency, arrival_rate, think, seed, prefer, strength,
             model_file, participant_sd, stimuli, instance, methods_text, statements_text,
             points, identities, task="ranking", pairs=None):
    """Simulated participants answering from a preference model.

    With --out, writes rankings.csv, likert.csv, participants.csv and
    datapackage.json as `caristudy export` does (by default the paper's design:
    12 identities, 5 methods, 3 statements on 5 points; --methods, --statements,
    --points and --identities give another design); with --url, drives the real
    study server over HTTP.
    """
    _check_counts(url, out, participants, concurrency, strength, participant_sd)
    methods, labels, statements, texts = _design(url, stimuli, methods_text, statements_text,
                                                 points, identities)
    model = _model(prefer, strength, model_file, participant_sd, methods, statements, points)
    if stimuli is not None and url is None:
        raise BadInput("--stimuli goes with --url (with --out the simulator knows the methods)")
    if instance is not None and stimuli is None:
        raise BadInput("--instance goes with --url and --stimuli (it names the images of the set)")
    if url is None and (arrival_rate is not None or think is not None):
        raise BadInput("--arrival-rate and --think go with --url")
    if url is not None:
        from caristudy.simulator import parse_think, run
        summary = run(url, participants=participants, concurrency=concurrency, seed=seed,
                      model=model, stimuli=stimuli, instance=instance, progress=True,
                      arrival_rate=arrival_rate,
                      think=None if think is None else parse_think(think))
        click.echo(json.dumps(summary, indent=1, default=str))
        return
    if task == "pairwise":
        return _simulate_pairwise(out, participants, seed, model, methods, identities, pairs)
    if pairs is not None:
        raise BadInput("--pairs goes with --task pairwise")
    _simulate_rankings(out, participants, seed, model, methods, labels, statements, texts,
                       identities)


def _check_counts(url, out, participants, concurrency, strength, participant_sd) -> None:
    """`caristudy simulate`: one of --url and --out, and the numbers in range."""
    if (url is None) == (out is None):
        raise BadInput("give exactly one of --url URL or --out DIR")
    if participants < 1:
        raise BadInput(f"--participants must be at least 1, got {participants}")
    if concurrency < 1:
        raise BadInput(f"--concurrency must be at least 1, got {concurrency}")
    if strength <= 0:
        raise BadInput(f"--strength must be positive, got {strength}")
    if participant_sd is not None and participant_sd < 0:
        raise BadInput(f"--participant-sd must be non-negative, got {participant_sd}")


def _design(url, stimuli, methods_text, statements_text, points, identities) -> tuple:
    """(methods, their labels, statements, their texts) of `caristudy simulate`: the
    paper's unless --methods / --statements say (--out) or the stimulus set does (--url)."""
    from caristudy_common.contract import (MAX_SCALE_POINTS, MAX_STATEMENTS, MAX_STUDY_METHODS,
                                           MIN_SCALE_POINTS, MIN_STUDY_METHODS, STATEMENTS)
    design_options = {"--methods": methods_text, "--statements": statements_text,
                      "--points": points, "--identities": identities}
    if url is not None and any(v is not None for v in design_options.values()):
        given = [k for k, v in design_options.items() if v is not None]
        raise BadInput(f"{', '.join(given)} go with --out (with --url the study file sets the "
                       f"design)")
    methods, labels = (METHODS, {}) if methods_text is None else _id_list(
        methods_text, "--methods", "method", MIN_STUDY_METHODS, MAX_STUDY_METHODS)
    if url is not None and stimuli is not None:
        # a study of its own: the methods are the stimulus set's
        from study_app.stimulus_set import load_stimulus_set
        methods = tuple(m for m in load_stimulus_set(stimuli).methods if m != "original")
    statements, texts = (STATEMENTS, {}) if statements_text is None else _id_list(
        statements_text, "--statements", "statement", 0, MAX_STATEMENTS)
    if points is not None and not MIN_SCALE_POINTS <= points <= MAX_SCALE_POINTS:
        raise BadInput(f"--points must be from {MIN_SCALE_POINTS} to {MAX_SCALE_POINTS}, "
                       f"got {points}")
    if identities is not None and identities < 1:
        raise BadInput(f"--identities must be at least 1, got {identities}")
    return methods, labels, statements, texts


def _simulate_rankings(out, participants, seed, model, methods, labels, statements, texts,
                       identities):
    """``caristudy simulate --out DIR`` (the ranking task): the export's CSVs and
    datapackage.json; ``labels`` and ``texts`` name some of the methods and statements."""
    from analysis.constants import IDENTITY_NAMES
    from analysis.synthetic import simulate_tables, simulated_design, write_tables
    names = IDENTITY_NAMES if identities in (None, len(IDENTITY_NAMES)) else \
        tuple(f"id{i:02d}" for i in range(1, identities + 1))
    tables = simulate_tables(model, participants=participants, seed=seed, identities=names,
                             methods=methods, statements=statements)
    design = simulated_design(methods, statements, model.points, labels=labels, texts=texts,
                              trials=len(names),
                              generator={"command": "caristudy simulate", "seed": seed,
                                         "participants": participants,
                                         "model": model.to_mapping()})
    paths = write_tables(tables, out, design=design)
    click.echo(json.dumps({"out": str(out), "participants": participants, "seed": seed,
                           "model": model.to_mapping(), "files": [str(p) for p in paths]},
                          indent=1))


def _pairwise_power(effect, sizes, sims, alpha, target, participant_sd, identities, seed, out,
                    as_json, methods_text, pairs):
    """``caristudy power --task pairwise``."""
    from analysis.pairwise_sim import pairwise_power
    from caristudy_common.contract import MAX_STUDY_METHODS, MIN_STUDY_METHODS
    if effect is None:
        raise BadInput("--task pairwise needs --effect (e.g. 'deep=1.5')")
    methods = METHODS if methods_text is None else _id_list(
        methods_text, "--methods", "method", MIN_STUDY_METHODS, MAX_STUDY_METHODS)[0]
    if sims < 1:
        raise BadInput(f"--sims must be at least 1, got {sims}")
    import math
    worth = _parse_effect(effect, methods)
    scores = {m: math.log(worth.get(m, 1.0)) / math.log(3.0) for m in methods}
    table = pairwise_power(scores, _parse_sizes(sizes), identities, pairs, reps=sims,
                           bias_sd=0.3 if participant_sd is None else participant_sd,
                           seed=seed, alpha=alpha)
    enough = {}
    for m, sub in table.dropna(subset=["power"]).groupby("method"):
        ok = sub[sub["power"] >= target]
        enough[m] = int(ok["participants"].min()) if len(ok) else None
    if out is not None:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        if str(out).endswith(".json"):
            Path(out).write_text(table.to_json(orient="records", indent=1))
        else:
            table.to_csv(out, index=False)
    if as_json:
        click.echo(json.dumps({"task": "pairwise", "scores_jod": scores,
                               "power": table.to_dict(orient="records"),
                               "smallest_sufficient": enough}, indent=1))
        return
    click.echo(table.to_string(index=False))
    for m, n in enough.items():
        click.echo(f"{m}: {'>= ' + str(n) if n else 'more than the largest size'} participants "
                   f"for power {target:g} against the best method")
