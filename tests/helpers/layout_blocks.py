"""The tile layout's area blocks without the rest of a layout, for tests/importers/test_layout.py."""

from __future__ import annotations

from snapseg.data.dataset import View
from snapseg.importers.layout import LayoutConfig, _Block, choose_layout


def plan_blocks(views: list[View], opt: LayoutConfig) -> tuple[list[_Block], list[str]]:
    """Tiles along every trajectory, grouped into area blocks with their split; plus notes."""
    _, blocks, notes = choose_layout(views, opt)
    return blocks, notes
