"""Which arithmetic the MLPs train in (``ImgConfig.precision``)."""

from __future__ import annotations

import pytest
import torch

from img_core.api import cpu_has_amx, precision_name, resolve_precision
from img_core.errors import InputError

CPU = torch.device("cpu")


def test_explicit_precisions_are_obeyed_on_any_device() -> None:
    assert resolve_precision("float32", CPU) is None
    assert resolve_precision("bfloat16", CPU) is torch.bfloat16
    assert resolve_precision("float32", torch.device("cuda")) is None


def test_auto_uses_bfloat16_only_on_an_amx_cpu() -> None:
    expected = torch.bfloat16 if cpu_has_amx() else None
    assert resolve_precision("auto", CPU) is expected
    assert resolve_precision("auto", torch.device("cuda")) is None  # untested there


def test_unknown_precision_is_refused_by_name() -> None:
    with pytest.raises(InputError, match="precision must be one of auto, float32, bfloat16"):
        resolve_precision("fp16", CPU)


def test_resolved_precisions_have_their_option_names() -> None:
    assert precision_name(resolve_precision("float32", CPU)) == "float32"
    assert precision_name(resolve_precision("bfloat16", CPU)) == "bfloat16"
