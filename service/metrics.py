"""Prometheus metrics of one app (its own registry, so tests can run several apps)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Histogram, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

STAGES = ("queue", "illumination", "raycast", "readback", "encode", "total")
_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)


class _WorkerCollector:
    def __init__(self, worker_ref) -> None:
        self._worker_ref = worker_ref

    def collect(self):
        worker = self._worker_ref()
        depth = GaugeMetricFamily("voxlight_queue_depth", "Render jobs waiting for the render thread")
        ready = GaugeMetricFamily("voxlight_renderer_ready", "1 when the render thread is up")
        gpu = GaugeMetricFamily("voxlight_gpu_bytes", "GPU memory held by volumes and illumination states")
        vols = GaugeMetricFamily("voxlight_gpu_volumes", "Volumes resident in the renderer")
        cache = CounterMetricFamily("voxlight_illumination_cache", "Illumination cache lookups and evictions",
                                    labels=["event"])
        jobs = CounterMetricFamily("voxlight_jobs", "Render jobs by outcome", labels=["outcome"])
        if worker is not None:
            depth.add_metric([], worker.depth)
            ready.add_metric([], 1 if worker.ready else 0)
            stats = worker.stats()
            gpu.add_metric([], float(stats.get("gpu_bytes", 0) or 0))
            v = stats.get("volumes", 0)
            vols.add_metric([], float(len(v) if isinstance(v, (list, dict)) else v or 0))
            c = stats.get("cache", {}) or {}
            for event in ("hits", "misses", "evictions"):
                cache.add_metric([event], float(c.get(event, 0) or 0))
            for outcome, n in worker.counts.items():
                jobs.add_metric([outcome], float(n))
        yield from (depth, ready, gpu, vols, cache, jobs)


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.stage = Histogram("voxlight_stage_seconds", "Latency of one frame by stage",
                               ["stage"], buckets=_BUCKETS, registry=self.registry)
        self.requests = Counter("voxlight_http_frames", "Frames answered over HTTP/WebSocket by route",
                                ["route", "status"], registry=self.registry)
        # DICOMweb: labelled by source name only (no study or patient data in metrics)
        self.dicomweb_fetches = Counter("voxlight_dicomweb_fetches", "Series fetches from DICOMweb sources by outcome",
                                        ["source", "outcome"], registry=self.registry)
        self.dicomweb_bytes = Counter("voxlight_dicomweb_bytes", "Bytes of DICOM instances fetched",
                                      ["source"], registry=self.registry)
        self.dicomweb_seconds = Histogram("voxlight_dicomweb_fetch_seconds", "Duration of a successful series fetch",
                                          ["source"], buckets=_BUCKETS + (60.0, 120.0, 300.0),
                                          registry=self.registry)
        self.dicomweb_checks = Counter("voxlight_dicomweb_access_checks", "Passthrough access checks by result",
                                       ["source", "result"], registry=self.registry)
        self._worker = None
        self.registry.register(_WorkerCollector(lambda: self._worker))

    def bind(self, worker) -> None:
        self._worker = worker

    def observe(self, timings_ms: dict[str, float]) -> None:
        for stage, ms in timings_ms.items():
            if stage in STAGES:
                self.stage.labels(stage).observe(ms / 1e3)

    def render(self) -> bytes:
        return generate_latest(self.registry)
