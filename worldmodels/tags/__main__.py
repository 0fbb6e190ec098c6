"""`python -m worldmodels.tags [TAG]`: list the experiment tags, or show one with its sources."""

from __future__ import annotations

import argparse

from worldmodels.core.errors import report_errors
from worldmodels.core.tags import SECTIONS, load, names


@report_errors
def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("tag", nargs="?", help="show this tag's values and where each comes from")
    args = parser.parse_args(argv)
    if args.tag is None:
        width = max(map(len, names()))
        for name in names():
            print(f"{name:<{width}}  {load(name).description}")
        return
    tag = load(args.tag)
    print(f"{tag.name}: {tag.description}" + (f" (extends {tag.extends})" if tag.extends else ""))
    print("pipeline: " + ", ".join(" ".join(step) for step in tag.pipeline))
    for section in SECTIONS:
        entries = tag.values.get(section, {})
        if entries:
            print(f"[{section}]")
            for key, (value, source) in entries.items():
                print(f"  {key:<26} {value!s:<16} {source}")


if __name__ == "__main__":
    main()
