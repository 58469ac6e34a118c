"""Fixtures of the contract suites: ``rig_kind`` (embedded, vcan, hardware) and ``contract_rig``."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from contract_rigs import ContractRig, open_contract_rig, rig_config, rig_params


@pytest.fixture(params=rig_params())
def rig_kind(request) -> str:
    return request.param


@pytest.fixture
def contract_rig(rig_kind) -> Iterator[ContractRig]:
    yield from open_contract_rig(rig_kind, rig_config(rig_kind))
