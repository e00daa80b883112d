"""Analyses of recorded demonstrations and policy evaluations: statistics, grasp segmentation, plots, reports.

No torch here: the analysis runs on a recorder's machine with the base install.
"""

from teleserver.analysis.grasp import grasp_forces, grasp_phase
from teleserver.analysis.report import markdown_table, write_report
from teleserver.analysis.stats import Comparison, Summary, compare, significance_marks, summarize

__all__ = ["Comparison", "Summary", "compare", "grasp_forces", "grasp_phase", "markdown_table",
           "significance_marks", "summarize", "write_report"]
