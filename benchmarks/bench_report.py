"""The benchmarks' shared tail: the machine they ran on, and their result written as ``<name>.json``
and ``<name>.md`` (atomically), the Markdown also printed."""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path

import torch

from physmani_ms.atomic_io import write_text_atomic


def machine() -> str:
    """The processor and CPU count, and the CUDA device's name where one exists: "x86_64, 16 CPUs, NVIDIA H100"."""
    text = f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs"
    if torch.cuda.is_available():
        text += f", {torch.cuda.get_device_name()}"
    return text


def write_report(out: Path, name: str, result: dict | list, markdown: str, echo: bool = True) -> None:
    """Write ``out/name.json`` (``result``, indented) and ``out/name.md`` (``markdown``, ending in a newline)
    atomically, creating ``out``; print the Markdown when ``echo``."""
    markdown = markdown if markdown.endswith("\n") else markdown + "\n"
    write_text_atomic(Path(out) / f"{name}.json", json.dumps(result, indent=2) + "\n")
    write_text_atomic(Path(out) / f"{name}.md", markdown)
    if echo:
        print(markdown, end="")
