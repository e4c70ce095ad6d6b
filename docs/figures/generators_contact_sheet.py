"""docs/generators_contact_sheet.png: the original and each method, per study identity.

``python docs/figures/generators_contact_sheet.py --out docs/generators_contact_sheet.png``
renders the study's view (30 degrees of yaw) of the first identities of the
study with the methods' default parameters (``stimuli.preview.method_sheet``).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from stimuli.preview import SHEET_IDENTITIES, SHEET_METHODS, method_sheet


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="PNG file to write")
    parser.add_argument("--identities", type=int, nargs="+", default=list(SHEET_IDENTITIES),
                        help="indices into the study's identities (0 = id01)")
    parser.add_argument("--methods", nargs="+", default=list(SHEET_METHODS))
    parser.add_argument("--cell", type=int, default=300, help="pixels per image")
    args = parser.parse_args(argv)
    sheet = method_sheet(args.identities, args.methods, cell=args.cell)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(args.out)
    print(args.out)


if __name__ == "__main__":
    main()
