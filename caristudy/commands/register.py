"""`caristudy faces register DIR --out DIR2`: bring a lab's own scans into the face set's topology.

Every OBJ/PLY scan of DIR (any topology, any unit) is registered to the
built-in face set's template; DIR2 becomes a face set in the built-in
topology, so the population statistics, the caricature set, geo's kNN and
the deep model apply to it (:mod:`stimuli.registration` does the work).
"""
from __future__ import annotations

import json

import click


@click.command("register")
@click.argument("folder", type=click.Path())
@click.option("--out", "out", type=click.Path(file_okay=False), required=True,
              help="Folder for the registered face set (PLY + faceset.json), registration.json "
                   "and registration.png.")
def register(folder, out):
    """Register every OBJ/PLY face scan of FOLDER (any topology, any unit) to the built-in
    face set's topology.

    Prints one JSON line per face (units found, median and 95th-percentile
    surface distance scan -> registered in the scan's units, landmark
    error, the fraction of the mask the scan observes and, where it is
    silent, the registered face's distance to the mean face there: that
    part is the face set's PCA prior's posterior mean given the rest).  A mesh that is not a face or has far too few vertices is
    refused (exit 2, naming the file).
    """
    def show(name, row):
        click.echo(json.dumps({"face": name, **{k: v for k, v in row.items() if k != "scan_to_registered"}}))

    from stimuli.registration import REPORT_NAME, SHEET_NAME, register_folder

    report = register_folder(folder, out, progress=show)
    click.echo(f"registered {len(report)} scans into {out} ({SHEET_NAME}, {REPORT_NAME})")
