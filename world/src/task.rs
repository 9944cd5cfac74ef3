//! The tasks the world judges, their success rules, time limits and seed ranges.

use std::fmt;
use std::str::FromStr;

/// A task of the simulated ALOHA world.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Task {
    /// The right gripper lifts the cube off the table: TransferCube's own reward reaches 2.
    Lift,
    /// gym-aloha's TransferCube: the cube ends in the left gripper, off the table (reward 4).
    TransferCube,
    /// gym-aloha's Insertion: the peg inserted in the socket (reward 4).
    Insertion,
}

/// A word that names no task.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown task {0:?}: expected lift, transfer_cube or insertion")]
pub struct UnknownTask(pub String);

/// Demonstration seeds are `0..EVAL_SEED_BASE`; evaluation seeds start here, so the two
/// never overlap.
pub const EVAL_SEED_BASE: u64 = 1_000_000;

impl Task {
    /// Every task.
    pub const ALL: [Task; 3] = [Task::Lift, Task::TransferCube, Task::Insertion];

    /// The name the command line, the records and the physics child use.
    pub const fn name(self) -> &'static str {
        match self {
            Task::Lift => "lift",
            Task::TransferCube => "transfer_cube",
            Task::Insertion => "insertion",
        }
    }

    /// The gym-aloha reward at which the task counts as done.
    pub const fn success_reward(self) -> u32 {
        match self {
            Task::Lift => 2,
            Task::TransferCube | Task::Insertion => 4,
        }
    }

    /// An episode's time limit in control ticks: the `aloha-sim` rig's `episode_steps` for
    /// the task (`rig/aloha-sim.toml`, which gives the reason for its number).
    pub fn time_limit_steps(self) -> u32 {
        self.time_limit_steps_in(midmoe_rig::Rig::aloha_sim())
            .expect("the compiled-in aloha-sim rig limits every task (tested)")
    }

    /// An episode's time limit in control ticks on `rig`.
    pub fn time_limit_steps_in(self, rig: &midmoe_rig::Rig) -> Result<u32, midmoe_rig::RigError> {
        rig.episode_steps_of(self.name())
    }

    /// The `i`-th evaluation seed.
    pub const fn eval_seed(i: u64) -> u64 {
        EVAL_SEED_BASE + i
    }

    /// Whether `seed` is an evaluation seed (demonstrations must not use one).
    pub const fn is_eval_seed(seed: u64) -> bool {
        seed >= EVAL_SEED_BASE
    }
}

impl fmt::Display for Task {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Task {
    type Err = UnknownTask;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Task::ALL
            .into_iter()
            .find(|t| t.name() == s)
            .ok_or_else(|| UnknownTask(s.to_owned()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tasks_parse_by_name_and_unknown_ones_are_named() {
        for t in Task::ALL {
            assert_eq!(t.name().parse::<Task>(), Ok(t));
        }
        let e = "stack".parse::<Task>().unwrap_err();
        assert!(e.to_string().contains("\"stack\""), "{e}");
        assert!(Task::is_eval_seed(Task::eval_seed(0)));
        assert!(!Task::is_eval_seed(49));
    }

    #[test]
    fn the_simulated_rig_limits_every_task_and_no_other() {
        let rig = midmoe_rig::Rig::aloha_sim();
        for t in Task::ALL {
            assert!(t.time_limit_steps() > 0, "{t}");
        }
        let named: Vec<&str> = rig.episode_steps().keys().map(String::as_str).collect();
        let mut tasks: Vec<&str> = Task::ALL.iter().map(|t| t.name()).collect();
        tasks.sort_unstable();
        assert_eq!(named, tasks);
    }
}
