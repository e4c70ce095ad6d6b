"""The documentation's registration sheet (``python docs/figures/registration.py --out docs``).

``registration_sheet.png``: the first held-out built-in identity of
``benchmarks/registration.py`` as its scans (cut at 8 %, 15 % and 25 % of the mask's
triangles, a hole with noise, +z up in centimetres, a whole head with ears,
neck and scalp, and a whole head cut, noisy, +z up, in inches), one row
each: scan | registered (blue where the scan is silent and the face is the
PCA prior's posterior mean) | scan coloured by its distance to the
registered face.  The figures of each row are printed.
"""
from __future__ import annotations

import runpy
from pathlib import Path

import click


@click.command()
@click.option("--out", type=click.Path(file_okay=False), default="docs", show_default=True)
def main(out):
    bench = runpy.run_path(str(Path(__file__).resolve().parents[2] / "benchmarks" / "registration.py"))
    # the benchmark's first identity (of its three: the sample depends on their number)
    bench["main"](["--identities", "3", "--limit", "1", "--sheet", str(Path(out) / "registration_sheet.png")])


if __name__ == "__main__":
    main()
