//! How overlapping chunks are combined, and how the choice is spelled in a config file
//! (`blend = "ensemble"` or `blend = { mode = "crossfade", ticks = 8 }`) and on the command
//! line (`--blend none|ensemble|crossfade`, optionally `ensemble:0.02` / `crossfade:8`).

use std::str::FromStr;

use serde::Deserialize;

/// ACT's temporal-ensembling decay (policy.md, "Executing chunks").
pub const DEFAULT_ENSEMBLE_M: f32 = 0.01;
/// Cross-fade length when none is given: 5 ticks = 100 ms at 50 Hz.
pub const DEFAULT_CROSSFADE_TICKS: u32 = 5;

/// How the chunk player combines the chunks that cover the control time.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(try_from = "BlendRepr")]
pub enum Blend {
    /// The newest chunk that covers the control time, alone.
    None,
    /// ACT temporal ensembling: every kept chunk that covers the control time, weighted
    /// `exp(−m·i)` with `i = 0` the oldest, normalised.
    Ensemble {
        /// Decay per chunk of age; larger favours the newest chunks (ACT uses 0.01).
        m: f32,
    },
    /// When a newer chunk takes over, fade linearly from the previous chunk to the new one
    /// over `ticks` samples (0 = switch at once).
    CrossFade {
        /// Control ticks the fade lasts.
        ticks: u32,
    },
}

impl Default for Blend {
    fn default() -> Self {
        Blend::Ensemble {
            m: DEFAULT_ENSEMBLE_M,
        }
    }
}

/// Why a blend spelling was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ParseBlendError {
    /// Not `none`, `ensemble` or `crossfade`.
    #[error("unknown blend mode (expected none, ensemble or crossfade)")]
    UnknownMode,
    /// A mode with a missing, extra or unreadable parameter.
    #[error("bad blend parameter (ensemble:<finite m>, crossfade:<ticks ≥ 1>; none takes none)")]
    BadParameter,
}

impl FromStr for Blend {
    type Err = ParseBlendError;

    fn from_str(text: &str) -> Result<Self, Self::Err> {
        let (mode, parameter) = match text.split_once(':') {
            Some((mode, parameter)) => (mode, Some(parameter)),
            None => (text, None),
        };
        match (mode, parameter) {
            ("none", None) => Ok(Blend::None),
            ("none", Some(_)) => Err(ParseBlendError::BadParameter),
            ("ensemble", None) => Ok(Blend::default()),
            ("ensemble", Some(p)) => match p.parse::<f32>() {
                Ok(m) if m.is_finite() => Ok(Blend::Ensemble { m }),
                _ => Err(ParseBlendError::BadParameter),
            },
            ("crossfade", None) => Ok(Blend::CrossFade {
                ticks: DEFAULT_CROSSFADE_TICKS,
            }),
            // A cross-fade of no ticks is `none`: said so rather than accepted as a fade.
            ("crossfade", Some(p)) => p
                .parse()
                .ok()
                .filter(|&ticks| ticks > 0)
                .map(|ticks| Blend::CrossFade { ticks })
                .ok_or(ParseBlendError::BadParameter),
            _ => Err(ParseBlendError::UnknownMode),
        }
    }
}

/// A config file may name the mode alone (defaults for its parameter) or give a table.
#[derive(Deserialize)]
#[serde(untagged)]
enum BlendRepr {
    Name(String),
    Table(BlendTable),
}

#[derive(Deserialize)]
#[serde(tag = "mode", rename_all = "lowercase", deny_unknown_fields)]
enum BlendTable {
    None,
    Ensemble {
        #[serde(default = "default_m")]
        m: f32,
    },
    CrossFade {
        #[serde(default = "default_ticks")]
        ticks: u32,
    },
}

fn default_m() -> f32 {
    DEFAULT_ENSEMBLE_M
}

fn default_ticks() -> u32 {
    DEFAULT_CROSSFADE_TICKS
}

impl TryFrom<BlendRepr> for Blend {
    type Error = ParseBlendError;

    fn try_from(repr: BlendRepr) -> Result<Self, Self::Error> {
        match repr {
            BlendRepr::Name(name) if name.contains(':') => Err(ParseBlendError::UnknownMode),
            BlendRepr::Name(name) => name.parse(),
            BlendRepr::Table(BlendTable::None) => Ok(Blend::None),
            BlendRepr::Table(BlendTable::Ensemble { m }) if m.is_finite() => {
                Ok(Blend::Ensemble { m })
            }
            BlendRepr::Table(BlendTable::Ensemble { .. }) => Err(ParseBlendError::BadParameter),
            BlendRepr::Table(BlendTable::CrossFade { ticks }) if ticks > 0 => {
                Ok(Blend::CrossFade { ticks })
            }
            BlendRepr::Table(BlendTable::CrossFade { .. }) => Err(ParseBlendError::BadParameter),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cross_fade_of_no_ticks_is_refused() {
        assert_eq!(
            "crossfade:0".parse::<Blend>(),
            Err(ParseBlendError::BadParameter)
        );
        let table = BlendRepr::Table(BlendTable::CrossFade { ticks: 0 });
        assert_eq!(Blend::try_from(table), Err(ParseBlendError::BadParameter));
        assert_eq!("crossfade:1".parse(), Ok(Blend::CrossFade { ticks: 1 }));
    }

    #[test]
    fn parses_the_cli_names_with_defaults_and_parameters() {
        assert_eq!("none".parse(), Ok(Blend::None));
        assert_eq!("ensemble".parse(), Ok(Blend::Ensemble { m: 0.01 }));
        assert_eq!("crossfade".parse(), Ok(Blend::CrossFade { ticks: 5 }));
        assert_eq!("ensemble:0.5".parse(), Ok(Blend::Ensemble { m: 0.5 }));
        assert_eq!("crossfade:8".parse(), Ok(Blend::CrossFade { ticks: 8 }));
    }

    #[test]
    fn refuses_unknown_names_and_bad_parameters() {
        assert_eq!(
            "Ensemble".parse::<Blend>(),
            Err(ParseBlendError::UnknownMode)
        );
        assert_eq!("".parse::<Blend>(), Err(ParseBlendError::UnknownMode));
        assert_eq!(
            "none:1".parse::<Blend>(),
            Err(ParseBlendError::BadParameter)
        );
        assert_eq!(
            "ensemble:nan".parse::<Blend>(),
            Err(ParseBlendError::BadParameter)
        );
        assert_eq!(
            "crossfade:-1".parse::<Blend>(),
            Err(ParseBlendError::BadParameter)
        );
    }

    #[derive(Deserialize)]
    struct File {
        blend: Blend,
    }

    fn from_toml(text: &str) -> Result<Blend, toml::de::Error> {
        toml::from_str::<File>(text).map(|f| f.blend)
    }

    #[test]
    fn deserialises_a_name_or_a_table() {
        assert_eq!(from_toml(r#"blend = "none""#).ok(), Some(Blend::None));
        assert_eq!(
            from_toml(r#"blend = "crossfade""#).ok(),
            Some(Blend::CrossFade { ticks: 5 })
        );
        assert_eq!(
            from_toml(r#"blend = { mode = "ensemble", m = 0.25 }"#).ok(),
            Some(Blend::Ensemble { m: 0.25 })
        );
        assert_eq!(
            from_toml(r#"blend = { mode = "crossfade" }"#).ok(),
            Some(Blend::CrossFade { ticks: 5 })
        );
        assert!(from_toml(r#"blend = "blend""#).is_err());
        assert!(from_toml(r#"blend = { mode = "ensemble", ticks = 3 }"#).is_err());
    }
}
