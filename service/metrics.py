"""Prometheus metrics read from the database at scrape time, so every API replica reports the same truth."""

from __future__ import annotations

from prometheus_client.core import CollectorRegistry, GaugeMetricFamily, SummaryMetricFamily
from prometheus_client.exposition import generate_latest
from sqlalchemy.orm import Session, sessionmaker

from service.store import jobs as job_rows


class JobCollector:
    """``registrar_jobs{status}``, ``registrar_queue_depth``, ``registrar_stage_duration_seconds{pipeline,stage}``."""

    def __init__(self, factory: sessionmaker[Session]) -> None:
        self.factory = factory

    def collect(self):
        with self.factory() as session:
            counts = job_rows.counts_by_status(session)
            stages = job_rows.stage_duration_totals(session)
        jobs = GaugeMetricFamily("registrar_jobs", "Jobs by status", labels=["status"])
        for status, n in sorted(counts.items()):
            jobs.add_metric([status], n)
        yield jobs
        yield GaugeMetricFamily("registrar_queue_depth", "Jobs queued and not yet started", value=counts["queued"])
        summary = SummaryMetricFamily(
            "registrar_stage_duration_seconds",
            "Wall time of pipeline stages of finished jobs",
            labels=["pipeline", "stage"],
        )
        for pipeline, stage, total, count in stages:
            summary.add_metric([pipeline, stage], count_value=count, sum_value=total)
        yield summary


def render(factory: sessionmaker[Session]) -> bytes:
    registry = CollectorRegistry()
    registry.register(JobCollector(factory))
    return generate_latest(registry)
