"""Parse a scrape of the coordinator's /metrics with the Prometheus project's own parser.

Usage: python prom_check.py SCRAPE_FILE

Parses the OpenMetrics text with prometheus_client's openmetrics parser (which rejects
malformed exposition), and checks the families the coordinator promises: run state, workers
per role, restarts, and gRPC request counts and latency histograms per method. Exits 1 on a
problem. Used by tests/tests/up.rs, in a venv it makes itself; not a runtime dependency.
"""

import sys

from prometheus_client.openmetrics.parser import text_string_to_metric_families


def fail(msg):
    print(f"prom_check: FAIL: {msg}")
    sys.exit(1)


def main():
    text = open(sys.argv[1]).read()
    fams = {f.name: f for f in text_string_to_metric_families(text)}
    for name, kind in [
        ("tpsp_policy_version", "gauge"),
        ("tpsp_env_steps", "gauge"),
        ("tpsp_env_steps_per_second", "gauge"),
        ("tpsp_workers", "gauge"),
        ("tpsp_worker_restarts", "counter"),
        ("tpsp_lambda", "gauge"),
        ("tpsp_buffer_size", "gauge"),
        ("tpsp_p_buffer", "gauge"),
        ("tpsp_delta_xi", "gauge"),
        ("tpsp_grpc_requests", "counter"),
        ("tpsp_grpc_request_duration_seconds", "histogram"),
    ]:
        if name not in fams:
            fail(f"no family {name}; have {sorted(fams)}")
        if fams[name].type != kind:
            fail(f"{name} is a {fams[name].type}, want {kind}")

    def value(name, sample_name=None, **labels):
        for s in fams[name].samples:
            if (sample_name is None or s.name == sample_name) and all(s.labels.get(k) == v for k, v in labels.items()):
                return s.value
        return None

    if not value("tpsp_policy_version") or value("tpsp_policy_version") < 2:
        fail(f"policy version {value('tpsp_policy_version')}")
    if not value("tpsp_env_steps") or value("tpsp_env_steps") <= 0:
        fail("no env steps")
    for role in ("learner", "actor", "perturber"):
        if value("tpsp_workers", role=role) is None:
            fail(f"no workers gauge for role {role}")
    if (value("tpsp_workers", role="actor") or 0) < 1:
        fail("no live actor")
    if (value("tpsp_worker_restarts", "tpsp_worker_restarts_total", role="actor") or 0) < 1:
        fail("the killed actor's restart is not counted")
    joins = value("tpsp_grpc_requests", "tpsp_grpc_requests_total", method="Join", code="Ok") or 0
    if joins < 3:
        fail(f"{joins} Join requests counted")
    n = value("tpsp_grpc_request_duration_seconds", "tpsp_grpc_request_duration_seconds_count", method="Heartbeat", code="Ok")
    if not n:
        fail("no Heartbeat latencies")
    print(f"prom_check: OK: {len(fams)} families; version {value('tpsp_policy_version')}, {joins:.0f} joins, {n:.0f} heartbeats timed")


if __name__ == "__main__":
    main()
