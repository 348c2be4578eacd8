"""Excitation signals: random-phase multisines and sines."""

from .multisine import MultisineLines, full_lines, multisine, odd_lines, sine

__all__ = ["MultisineLines", "full_lines", "multisine", "odd_lines", "sine"]
