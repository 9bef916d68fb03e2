"""schemathesis, an OpenAPI fuzzer, on every route of the app in-process: no 5xx, and every status, content type
and body as the schema documents. Fixed seed and bounded examples (a few seconds)."""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from serve.app import Settings, create_app

CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance]


@pytest.fixture(scope="module")
def api(export_artifacts):
    # One request at a time: a queue timeout here would be the machine's hiccup, not admission control, which
    # tests/test_serve_load.py covers (a 500 ms default once turned a 518 ms wait in a full suite run into a 503).
    app_settings = Settings(warmup=False, max_agents=32, max_polylines=64, queue_timeout_ms=60_000)
    app = create_app(export_artifacts, app_settings, api_key="")
    return schemathesis.openapi.from_asgi("/openapi.json", app)


schema = schemathesis.pytest.from_fixture("api")


@schema.parametrize()
@settings(max_examples=25, derandomize=True, deadline=None, database=None,
          suppress_health_check=list(HealthCheck))
def test_fuzzed_requests_get_documented_answers(case):
    case.call_and_validate(checks=CHECKS)
