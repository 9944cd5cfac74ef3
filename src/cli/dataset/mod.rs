//! `midmoe relabel` and `midmoe weights`: the arguments, turned into `midmoe_dataset`'s
//! options; the passes themselves are that crate's. Both need the root crate's `hdf5`
//! feature (the system libhdf5); without it the commands exist but say how to get them.

mod args;
mod progress;

use midmoe_dataset::{Progress as _, WeightsOutcome};

pub(crate) use args::{RelabelArgs, WeightsArgs};
use progress::Progress;

use crate::cli::CliError;

/// The test hook: `MIDMOE_TEST_STOP_AFTER_EPISODES=n` makes `weights` stop half-way
/// through the episode after the `n`-th one it computed and the process exit (status 75,
/// no cleanup, as a kill would), so tests can interrupt a run at a known point.
pub const STOP_AFTER_ENV: &str = "MIDMOE_TEST_STOP_AFTER_EPISODES";

/// The exit status of a run the test hook stopped.
const STOPPED_EXIT: i32 = 75;

/// Runs `midmoe relabel`.
pub fn relabel(args: RelabelArgs) -> Result<(), CliError> {
    let options = midmoe_dataset::RelabelOptions {
        dataset: args.dataset,
        out: args.out,
        rig: args.rig,
        horizon_points: args.horizon_points,
        horizon_stride: args.horizon_stride,
    };
    midmoe_dataset::relabel(&options, &mut Progress::new()).map_err(CliError::Dataset)
}

/// Runs `midmoe weights`.
pub fn weights(args: WeightsArgs) -> Result<(), CliError> {
    let stop_after_episodes = match std::env::var(STOP_AFTER_ENV) {
        Ok(v) => Some(v.parse().map_err(|_| {
            CliError::Argument(format!("{STOP_AFTER_ENV}={v:?}: not a number of episodes"))
        })?),
        Err(_) => None,
    };
    let options = midmoe_dataset::WeightsOptions {
        dataset: args.dataset,
        model: args.model,
        weights: args.weights,
        calibration: args.calibration,
        lambda: args.lambda.into(),
        horizon: args.horizon,
        rig: args.rig,
        backend: args.backend.into(),
        bins: args.bins,
        out: args.out,
        stop_after_episodes,
    };
    let mut progress = Progress::new();
    match midmoe_dataset::weights(&options, &mut progress).map_err(CliError::Dataset)? {
        WeightsOutcome::Finished => Ok(()),
        WeightsOutcome::Stopped { episode, frame } => {
            progress.note(&format!(
                "{episode}: stopping at frame {frame} ({STOP_AFTER_ENV} set)"
            ));
            std::process::exit(STOPPED_EXIT);
        }
    }
}
