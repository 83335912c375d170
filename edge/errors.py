"""roughlog's exceptions: one root, `RoughlogError`, and where each subclass lives.

Every exception roughlog raises on purpose derives from `RoughlogError`, so a
script can catch them all at once; each also derives from the built-in exception
that describes it (`ValueError` for bad input, `RuntimeError`/`OSError` for the
state of the machine), so code that catches those keeps working. The root is
defined in `drivers.errors` (the lowest layer: `drivers` imports nothing of
`edge`, and the drivers' own root `DriverError` derives from it) and imported
from here.

==========================================  ========================================================
class                                       raised when
==========================================  ========================================================
`drivers.errors.DriverError`                root of the drivers' errors
`drivers.errors.UnknownSourceError`         an ADC source kind the registry does not know (ValueError)
`drivers.errors.SourceStateError`           an ADC source read before start / after close (RuntimeError)
`edge.core.params.ParameterError`           a parameter out of its range (ValueError); `.problems`
                                            lists every problem, one line each
`edge.core.params.SampleRateError`          a sample rate below 2 v_max / lambda_min (ParameterError)
`edge.core.route.RouteError`                a route file that cannot be used (ValueError)
`edge.formats.rawlog.RawFormatError`        a raw MCAP that is not roughlog's or is damaged (ValueError)
`edge.service.config.ConfigError`           the daemon's configuration (ValueError); `.problems`
`edge.upload.UploadError`                   an upload attempt failed; `TransportError` (the depot),
                                            `FileRejected` / `HashMismatch` (one file)
`edge.upload.CredentialError`               the token file is unusable (ParameterError)
`edge.upload.OutboxLocked`                  another process holds the outbox (RuntimeError)
`edge.depot.aggregate.AggregateError`       summaries that cannot be aggregated (ValueError)
`edge.depot.plots.PlotError`                nothing to plot, or bad plot input (ValueError)
`edge.depot.calibration.CalibrationError`   a calibration that cannot be made (ValueError)
`edge.depot.dataset.DatasetError`           a depot dataset or upload root that cannot be used (ValueError)
`edge.depot.query.EngineError`              a query engine (DuckDB, Spark) that cannot start or failed (RuntimeError)
`edge.depot.report.ReportError`             nothing to put in the network map, or bad options (ValueError)
`sim.scenario.ScenarioError`                a scenario file out of range (ParameterError)
`hil.netns.NetnsError`                      a network namespace cannot be made (RuntimeError)
`hil.rigs.RigUnavailable`                   a HIL transport is not available here (RuntimeError)
`hil.guest.GuestError`                      the SocketCAN guest cannot be built or started (RuntimeError)
==========================================  ========================================================
"""

from __future__ import annotations

from drivers.errors import DriverError, RoughlogError, SourceStateError, UnknownSourceError

__all__ = ["DriverError", "RoughlogError", "SourceStateError", "UnknownSourceError"]
