"""The report's sections for study versions, pilots and between-subject conditions.

Inserted by :func:`analysis.report.render_report` before "Beyond the paper"
(:func:`insert_sections`); empty for data without versions, pilots or conditions.
"""
from __future__ import annotations

from html import escape

from analysis.report import _ok, fmt_num, fmt_p, fmt_small, friedman_text

#: The heading the sections go before.
ANCHOR = "<h2>Beyond the paper</h2>"


def _f_text(r: dict) -> str:
    """ "F(1, 38) = 0.71, p = .405, ηp² = .018" """
    if not _ok(r.get("F")):
        return "F undefined (no variance)"
    s = f"F({r['df1']}, {r['df2']}) = {fmt_num(r['F'])}, {fmt_p(r['p'])}"
    if _ok(r.get("eps_gg")):
        s += f" (Greenhouse-Geisser \u03b5 = {fmt_small(r['eps_gg'])}, {fmt_p(r['p_gg'], 'p')})"
    return s + f", \u03b7p\u00b2 = {fmt_small(r['np2'], 3)}"


def versions_html(st: dict) -> str:
    """One paragraph: the versions analysed and the pilots (nothing for older exports)."""
    parts = []
    v = st.get("versions")
    if v:
        others = [x for x in v["present"] if x not in v["analysed"]]
        parts.append(f"Study version{'s' if len(v['analysed']) > 1 else ''} "
                     f"{', '.join(map(str, v['analysed']))} analysed"
                     + (f" (version{'s' if len(others) > 1 else ''} "
                        f"{', '.join(map(str, others))} left out: a changed design is not "
                        f"pooled)" if others else "") + ".")
    p = st.get("pilots")
    if p and p["n"]:
        parts.append(f"{p['n']} pilot participant(s) "
                     + ("included (--include-pilot)." if p["included"] else "left out."))
    if not parts:
        return ""
    return f'<p class="result">{escape(" ".join(parts))}</p>\n'


def conditions_html(st: dict, label) -> str:
    """The "Conditions" section, written as a results section states it."""
    c = st.get("conditions")
    if not c:
        return ""
    comp = c["comparison"]
    out = ["<h2>Conditions</h2>"]
    sizes = ", ".join(f"{escape(n)} (n = {k})" for n, k in c["n"].items())
    out.append(f'<p class="result">Participants were assigned to {len(c["names"])} '
               f"between-subject conditions: {sizes}. The sections above pool them on the "
               f"{len(comp['methods'])} methods they share "
               f"({escape(', '.join(label(m) for m in comp['methods']))}).</p>")
    for name, s in c["by_condition"].items():
        ar = s["average_rank"]
        means = ", ".join(f"{label(m)} {fmt_num(x)}" for m, x in ar["mean"].items())
        out.append(f"<h3>Condition {escape(name)}</h3>")
        out.append(f'<p class="result">n = {s["n_participants"]}; average ranks: '
                   f"{escape(means)}; {escape(friedman_text(ar['friedman']))}.</p>")
    for s, rows in comp["likert"].items():
        by = {r["Source"]: r for r in rows}
        out.append(f"<h3>Likert &lsquo;{escape(s)}&rsquo;: conditions compared</h3>")
        out.append('<p class="result">A mixed ANOVA (condition between, method within '
                   f"participants): condition {escape(_f_text(by['condition']))}; method "
                   f"{escape(_f_text(by['method']))}; condition &times; method "
                   f"{escape(_f_text(by['Interaction']))}.</p>")
    if comp["rankings"]:
        a, b = c["names"][:2]
        cells = []
        for m, r in comp["rankings"].items():
            cells.append(f"<tr><td>{escape(label(m))}</td><td>{fmt_num(r['mean'][a])}</td>"
                         f"<td>{fmt_num(r['mean'][b])}</td><td>{fmt_num(r['U'], 1)}</td>"
                         f"<td>{escape(fmt_p(r['p']))}</td>"
                         f"<td>{escape(fmt_p(r['p_holm'], 'p_Holm'))}</td></tr>")
        sig = [label(m) for m, r in comp["rankings"].items()
               if _ok(r["p_holm"]) and r["p_holm"] < 0.05]
        out.append("<h3>Rankings: conditions compared</h3>")
        out.append(f'<p class="result">Mann-Whitney tests of the participants\' average rank '
                   f"of each shared method between {escape(a)} and {escape(b)}, Holm over the "
                   f"{len(comp['rankings'])} methods: the conditions differ for "
                   f"{escape(', '.join(sig)) if sig else 'none of them'}.</p>")
        out.append(f"<table><tr><th>method</th><th>mean rank {escape(a)}</th>"
                   f"<th>mean rank {escape(b)}</th><th>U</th><th>p</th><th>p (Holm)</th></tr>"
                   + "".join(cells) + "</table>")
    return "\n".join(out) + "\n"


def insert_sections(html: str, st: dict, label) -> str:
    """``html`` with the versions paragraph after "Participants" and the conditions section
    before "Beyond the paper"."""
    v = versions_html(st)
    if v:
        html = html.replace("<h2>Average rankings</h2>", v + "\n<h2>Average rankings</h2>", 1)
    c = conditions_html(st, label)
    if c:
        html = html.replace(ANCHOR, c + "\n" + ANCHOR, 1)
    return html
