"""Draws docs/architecture.png, the layers of the packages (run: python docs/figures/architecture.py)."""
from pathlib import Path

import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.patches import FancyBboxPatch, FancyArrowPatch

fig, ax = plt.subplots(figsize=(8, 4.6), dpi=110)
ax.set_xlim(0, 10); ax.set_ylim(-0.2, 6); ax.axis("off")
def box(x, y, w, h, title, sub, color):
    ax.add_patch(FancyBboxPatch((x, y), w, h, boxstyle="round,pad=0.05", fc=color, ec="#333", lw=1.2))
    ax.text(x + w / 2, y + h * 0.62, title, ha="center", va="center", fontsize=12, weight="bold")
    ax.text(x + w / 2, y + h * 0.28, sub, ha="center", va="center", fontsize=8.5, color="#333")
box(0.3, 4.6, 9.4, 1.1, "caristudy  (ceiling)", "command line (one COMMANDS table), demo, live simulator, db -> analysis wiring", "#f3d9b1")
box(0.3, 2.3, 2.0, 1.5, "generators", "faces, method table,\nregistration, photo fit", "#cfe3f7")
box(3.0, 2.3, 2.0, 1.5, "stimuli", "render, sketch,\nstimulus sets, studio", "#cfe3f7")
box(5.45, 2.3, 2.0, 1.5, "study_app", "Flask study, admin,\nexport", "#cfe3f7")
box(7.7, 2.3, 2.0, 1.5, "analysis", "statistics, figures,\nreport, power", "#cfe3f7")
box(0.3, 0.3, 9.4, 1.1, "caristudy_common  (floor)", "errors, paths, TOML, typed parameters (Param), JSON, contract ids and columns", "#d8efd0")
def arrow(x0, y0, x1, y1, **kw):
    ax.add_patch(FancyArrowPatch((x0, y0), (x1, y1), arrowstyle="-|>", mutation_scale=14, lw=1.4, color="#333", **kw))
arrow(2.95, 3.05, 2.4, 3.05)   # stimuli -> generators
ax.text(2.67, 3.25, "may\nimport", ha="center", fontsize=7)
for x in (1.3, 4.0, 6.45, 8.7):
    arrow(x, 4.55, x, 3.85)
    arrow(x, 2.25, x, 1.45)
ax.text(2.65, 4.2, "imports any part", ha="center", fontsize=8)
ax.text(5.25, 1.75, "every package may import the floor; the floor imports none of them", ha="center", fontsize=8, bbox=dict(fc="white", ec="none"))
ax.text(5.0, 0.05, "no other arrows between the parts, none inside functions, no import circle in a package (tests/test_architecture.py)", ha="center", fontsize=8, style="italic")
fig.tight_layout()
fig.savefig(Path(__file__).resolve().parent.parent / "architecture.png")
