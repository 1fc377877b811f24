"""``cues3d eval-summary``: per-scene tables of many ``cues3d eval`` results."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import List

import tyro

from cues3d_ns.io.layout import SUMMARY_MD
from cues3d_ns.runs.eval_summary import SummaryError, find_eval_files, write_summary


@dataclass
class EvalSummary:
    """Per-scene rows and the mean over scenes of many `cues3d eval` results (the paper's appendix tables), as Markdown + CSV."""

    inputs: tyro.conf.Positional[List[Path]]
    """eval.json files, run folders, config.yml files, or folders to search for eval.json (e.g. a cues3d batch DIR)."""
    output: Path = Path(SUMMARY_MD)
    """Markdown file to write (the CSV goes next to it, same name .csv); a folder means FOLDER/summary.md."""
    title: str = "Cues3D evaluation summary"
    """Heading of the Markdown file."""

    def main(self) -> None:
        from nerfstudio.utils.rich_utils import CONSOLE

        try:
            files = find_eval_files(self.inputs)
            write_summary(files, self.output, title=self.title, console=CONSOLE)
        except SummaryError as err:
            raise SystemExit(f"cues3d eval-summary: {err}") from None
        md = self.output if self.output.suffix == ".md" else self.output / SUMMARY_MD
        CONSOLE.print(f"Wrote {md} and {md.with_suffix('.csv')} ({len(files)} scenes)")
