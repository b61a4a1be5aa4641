//! The identification method as a person chooses it (names and numbers),
//! kept as text for replay. Pure.

use super::SessionError;
use crate::calibration::identify::{GaIdentifySettings, LinearSettings};
use crate::calibration::Method;
use crate::optimize::ga::GaSettings;
use std::collections::BTreeMap;

/// `--method`, `--weights`, GA and linear settings.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MethodChoice {
    /// `lm` (default), `linear` or `ga`.
    pub method: String,
    /// GA fitness weights `W1,W2` (Eq. 4.30).
    pub weights: String,
    /// GA seed.
    pub seed: u64,
    /// GA population.
    pub population: usize,
    /// GA generations.
    pub generations: usize,
    /// GA runs averaged (Eq. 5.8).
    pub runs: usize,
    /// Linear: no Jacobian normalisation (Eq. 4.24).
    pub no_normalize: bool,
}

impl Default for MethodChoice {
    fn default() -> Self {
        Self {
            method: "lm".into(),
            weights: "1,1".into(),
            seed: 0,
            population: 500,
            generations: 500,
            runs: 1,
            no_normalize: false,
        }
    }
}

impl MethodChoice {
    /// The method.
    ///
    /// # Errors
    /// An unknown method or bad weights.
    pub fn to_method(&self) -> Result<Method, SessionError> {
        match self.method.as_str() {
            "lm" => Ok(Method::Lm),
            "linear" => {
                Ok(Method::Linear(LinearSettings { normalize: !self.no_normalize, ..Default::default() }))
            }
            "ga" => {
                let w: Vec<f64> = self.weights.split(',').filter_map(|x| x.trim().parse().ok()).collect();
                if w.len() != 2 || w.iter().any(|x| !x.is_finite() || *x < 0.0) || w.iter().all(|x| *x == 0.0)
                {
                    return Err(SessionError::Usage(format!(
                        "--weights {:?}: expected two non-negative numbers W1,W2, not both 0",
                        self.weights
                    )));
                }
                Ok(Method::Ga(GaIdentifySettings {
                    ga: GaSettings {
                        population: self.population,
                        generations: self.generations,
                        stall_generations: self.generations,
                        seed: self.seed,
                        ..GaSettings::default()
                    },
                    weights: (w[0], w[1]),
                    runs: self.runs.max(1),
                    ..Default::default()
                }))
            }
            other => {
                Err(SessionError::Usage(format!("unknown --method {other:?}; expected lm, linear or ga")))
            }
        }
    }

    /// Into a configuration record.
    pub fn write_to(&self, c: &mut BTreeMap<String, String>) {
        c.insert("method".into(), self.method.clone());
        c.insert("weights".into(), self.weights.clone());
        c.insert("seed".into(), self.seed.to_string());
        c.insert("population".into(), self.population.to_string());
        c.insert("generations".into(), self.generations.to_string());
        c.insert("runs".into(), self.runs.to_string());
        c.insert("no_normalize".into(), self.no_normalize.to_string());
    }

    /// From a recorded configuration (defaults for what is missing).
    #[must_use]
    pub fn read_from(c: &BTreeMap<String, String>) -> Self {
        let d = Self::default();
        let get = |k: &str| c.get(k).cloned();
        let num = |k: &str, v: usize| get(k).and_then(|s| s.parse().ok()).unwrap_or(v);
        Self {
            method: get("method").unwrap_or(d.method),
            weights: get("weights").unwrap_or(d.weights),
            seed: get("seed").and_then(|s| s.parse().ok()).unwrap_or(d.seed),
            population: num("population", d.population),
            generations: num("generations", d.generations),
            runs: num("runs", d.runs),
            no_normalize: get("no_normalize").is_some_and(|s| s == "true"),
        }
    }
}
