//! [`run_federation`]: one method's rounds, from a restored or fresh start to its
//! deployment, over whatever transport carries them — the in-memory one of
//! `robofl simulate` or the gRPC one of `robofl server`.

use std::path::Path;
use std::time::Instant;

use robofl_federation::engine::{run_rounds, RoundRecord, Transport};
use robofl_federation::method::Method;
use robofl_federation::strategy::{Deployment, FederationError};

use crate::driver::Progress;
use crate::run_dir::{commit_round, restore_round_state, LatestRound, RoundLog, RunArtifacts};
use crate::{FederationParts, RunError};

/// What a finished federation leaves: what each owner deploys and every round's record.
pub struct FederationOutcome {
    pub deployment: Deployment,
    pub records: Vec<RoundRecord>,
    /// Training wall time over every session of this method (a resumed run adds up).
    pub train_seconds: f64,
}

/// Run `method` to its last round under `method_dir`: restore the last committed round
/// (strategy and the transport's local clients), run the remaining rounds — each one
/// committed to disk, logged, reported to `progress`, then shown to `on_round` with the
/// transport as the round left it — and write the deployment.
pub fn run_federation<T: Transport>(
    parts: &FederationParts,
    method: Method,
    transport: &mut T,
    method_dir: &Path,
    progress: &mut dyn FnMut(Progress),
    mut on_round: impl FnMut(&RoundRecord, &T) -> Result<(), FederationError>,
) -> Result<FederationOutcome, RunError> {
    let started = Instant::now();
    std::fs::create_dir_all(method_dir).map_err(|source| RunError::Io { file: method_dir.into(), source })?;
    let mut strategy = parts.strategy(method)?;
    let mut latest = match restore_round_state(method_dir, strategy.as_mut(), transport.local_clients_mut())?
    {
        Some(l) => {
            progress(Progress::Resumed { method, round: l.round });
            l
        }
        None => LatestRound::default(),
    };
    let earlier_seconds = latest.train_seconds;
    let engine = parts.engine(latest.round.min(parts.config.rounds));
    let mut artifacts = RunArtifacts { dir: method_dir.to_path_buf() };
    let mut log = RoundLog::new(method_dir, &latest.records);
    run_rounds(strategy.as_mut(), transport, &engine, &mut artifacts, |record, strategy, transport| {
        let seconds = earlier_seconds + started.elapsed().as_secs_f64();
        commit_round(
            method_dir,
            &mut latest,
            record,
            seconds,
            strategy,
            transport.local_clients(),
            &mut log,
        )?;
        progress(Progress::Round { method, record });
        on_round(record, transport)
    })?;
    let deployment = strategy.deployment();
    parts.save_deployment(method_dir, &deployment)?;
    Ok(FederationOutcome {
        deployment,
        records: latest.records,
        train_seconds: earlier_seconds + started.elapsed().as_secs_f64(),
    })
}
