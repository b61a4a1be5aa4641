//! A real-coded genetic algorithm in the style of MATLAB's `ga`, which the
//! thesis used (§4.2.1, Fig. 4-2; §5.3; §6.4-6.6): uniform initial
//! population inside bounds, rank fitness scaling, stochastic-uniform
//! selection, elitism, intermediate crossover for a fraction of the
//! children, adaptive Gaussian mutation for the rest, optional
//! subpopulations with migration, and a stall limit.
//!
//! Pure: no I/O. The random number generator is seeded from
//! [`GaSettings::seed`] and only used on the calling thread; fitness
//! evaluations run in parallel (rayon) but are pure, so results are
//! identical for any number of threads.
//!
//! The thesis does not publish its operator settings beyond population size,
//! generations and stall limit; the others are MATLAB's documented defaults
//! (elite 5%, crossover fraction 0.8, 20 generations between migrations,
//! migration fraction 0.2).

use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use rand_xoshiro::Xoshiro256PlusPlus;
use rayon::prelude::*;
use serde::Serialize;

/// GA settings. Defaults are the thesis' cylinder settings (§5.5: population
/// 500, 1000 generations, stall limit 1000) with MATLAB's operator defaults.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct GaSettings {
    /// Individuals per subpopulation. Default: 500.
    pub population: usize,
    /// Maximum generations. Default: 1000.
    pub generations: usize,
    /// Stop after this many generations whose relative improvement of the
    /// best fitness is below `function_tolerance`. Default: 1000.
    pub stall_generations: usize,
    /// Relative improvement that counts as progress. Default: 1e-6 (MATLAB).
    pub function_tolerance: f64,
    /// Fraction of each population kept unchanged as elite. Default: 0.05.
    pub elite_fraction: f64,
    /// Fraction of the non-elite children made by crossover. Default: 0.8.
    pub crossover_fraction: f64,
    /// Largest mutation step as a multiple of the population's spread per
    /// gene (the step adapts between 0.001 and this). Default: 1.0.
    pub mutation_scale: f64,
    /// Number of subpopulations (1 = no migration). Default: 1.
    pub subpopulations: usize,
    /// Generations between migrations. Default: 20.
    pub migration_interval: usize,
    /// Fraction of a subpopulation that migrates. Default: 0.2.
    pub migration_fraction: f64,
    /// Seed of the random number generator. Default: 0.
    pub seed: u64,
}

impl Default for GaSettings {
    fn default() -> Self {
        Self {
            population: 500,
            generations: 1000,
            stall_generations: 1000,
            function_tolerance: 1e-6,
            elite_fraction: 0.05,
            crossover_fraction: 0.8,
            mutation_scale: 1.0,
            subpopulations: 1,
            migration_interval: 20,
            migration_fraction: 0.2,
            seed: 0,
        }
    }
}

/// One generation's statistics (for convergence plots like Figs. 6-9..6-14).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct GenerationStats {
    /// Generation number, from 1.
    pub generation: usize,
    /// Best fitness so far.
    pub best: f64,
    /// Mean fitness of the current population(s).
    pub mean: f64,
}

/// Why the GA stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    /// Ran all generations.
    Generations,
    /// The stall limit was reached.
    Stall,
}

/// Result of a GA run.
#[derive(Debug, Clone, Serialize)]
pub struct GaResult {
    /// Best individual found.
    pub best: Vec<f64>,
    /// Its fitness.
    pub best_fitness: f64,
    /// Generations run.
    pub generations: usize,
    /// Fitness evaluations.
    pub evaluations: usize,
    /// Why it stopped.
    pub stopped_by: StopReason,
    /// Per-generation statistics.
    pub trace: Vec<GenerationStats>,
    /// The settings used (seed included), for the audit log.
    pub settings: GaSettings,
}

/// Errors of the GA.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum GaError {
    /// A bound is not finite or `lower > upper`.
    #[error("bound {index} is invalid: [{lower}, {upper}]")]
    InvalidBound {
        /// Which parameter.
        index: usize,
        /// Lower bound.
        lower: f64,
        /// Upper bound.
        upper: f64,
    },
    /// A setting is out of range.
    #[error("invalid GA setting: {0}")]
    InvalidSetting(&'static str),
}

struct Individual {
    genes: Vec<f64>,
    fitness: f64,
}

fn evaluate<F: Fn(&[f64]) -> f64 + Sync>(f: &F, genes: &[Vec<f64>]) -> Vec<f64> {
    genes
        .par_iter()
        .map(|g| {
            let v = f(g);
            // A NaN fitness must never win a comparison.
            if v.is_nan() {
                f64::INFINITY
            } else {
                v
            }
        })
        .collect()
}

/// Stochastic uniform selection (Baker 1987) on rank-scaled fitness
/// (expectation ∝ 1/√rank, MATLAB's `fitscalingrank`). `sorted` is ordered
/// best first. Returns `count` parent indices.
fn select_parents(rng: &mut Xoshiro256PlusPlus, n: usize, count: usize) -> Vec<usize> {
    let w: Vec<f64> = (1..=n).map(|r| 1.0 / (r as f64).sqrt()).collect();
    let total: f64 = w.iter().sum();
    let step = total / count as f64;
    let mut pointer = rng.gen::<f64>() * step;
    let (mut acc, mut i) = (w[0], 0);
    let mut out = Vec::with_capacity(count);
    for _ in 0..count {
        while pointer > acc && i + 1 < n {
            i += 1;
            acc += w[i];
        }
        out.push(i);
        pointer += step;
    }
    // Shuffle so that pairs are not always neighbours in rank.
    for k in (1..out.len()).rev() {
        let j = rng.gen_range(0..=k);
        out.swap(k, j);
    }
    out
}

/// Minimise `f` over the box `bounds` (inclusive).
///
/// `on_generation` is called after every generation (progress bars, traces).
///
/// # Errors
/// Invalid bounds or settings.
pub fn minimize<F>(
    f: &F,
    bounds: &[(f64, f64)],
    settings: &GaSettings,
    mut on_generation: impl FnMut(&GenerationStats),
) -> Result<GaResult, GaError>
where
    F: Fn(&[f64]) -> f64 + Sync,
{
    for (index, &(lower, upper)) in bounds.iter().enumerate() {
        if !(lower.is_finite() && upper.is_finite() && lower <= upper) {
            return Err(GaError::InvalidBound { index, lower, upper });
        }
    }
    if settings.population < 4 {
        return Err(GaError::InvalidSetting("population must be at least 4"));
    }
    if settings.generations == 0 || settings.subpopulations == 0 {
        return Err(GaError::InvalidSetting("generations and subpopulations must be positive"));
    }
    if !(0.0..=1.0).contains(&settings.crossover_fraction) || !(0.0..1.0).contains(&settings.elite_fraction) {
        return Err(GaError::InvalidSetting("fractions must lie in [0, 1]"));
    }
    let dim = bounds.len();
    let width: Vec<f64> = bounds.iter().map(|(l, u)| u - l).collect();
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(settings.seed);
    let n = settings.population;
    let elite = ((settings.elite_fraction * n as f64).ceil() as usize).clamp(1, n - 1);
    let mut pops: Vec<Vec<Individual>> = Vec::with_capacity(settings.subpopulations);
    let mut evaluations = 0;
    for _ in 0..settings.subpopulations {
        let genes: Vec<Vec<f64>> = (0..n)
            .map(|_| bounds.iter().map(|&(l, u)| if u > l { rng.gen_range(l..=u) } else { l }).collect())
            .collect();
        let fit = evaluate(f, &genes);
        evaluations += n;
        let mut pop: Vec<Individual> =
            genes.into_iter().zip(fit).map(|(genes, fitness)| Individual { genes, fitness }).collect();
        pop.sort_by(|a, b| a.fitness.total_cmp(&b.fitness));
        pops.push(pop);
    }
    let mut scale = vec![settings.mutation_scale; settings.subpopulations];
    let mut trace = Vec::with_capacity(settings.generations);
    let best_of =
        |pops: &Vec<Vec<Individual>>| pops.iter().map(|p| p[0].fitness).fold(f64::INFINITY, f64::min);
    let mut best_history = vec![best_of(&pops)];
    let mut stopped_by = StopReason::Generations;
    let mut generation = 0;
    while generation < settings.generations {
        generation += 1;
        for (s, pop) in pops.iter_mut().enumerate() {
            let prev_best = pop[0].fitness;
            let n_children = n - elite;
            let n_cross = (settings.crossover_fraction * n_children as f64).round() as usize;
            let parents = select_parents(&mut rng, n, 2 * n_cross + (n_children - n_cross));
            let mut children: Vec<Vec<f64>> = Vec::with_capacity(n_children);
            // Extended intermediate crossover (Mühlenbein & Schlierkamp-Voosen
            // 1993): child = p1 + u ⊙ (p2 − p1), u ~ U(−0.25, 1.25) per gene,
            // so recombination can step slightly beyond its parents.
            for k in 0..n_cross {
                let (a, b) = (&pop[parents[2 * k]].genes, &pop[parents[2 * k + 1]].genes);
                children.push(
                    (0..dim)
                        .map(|d| {
                            let u = rng.gen::<f64>() * 1.5 - 0.25;
                            (a[d] + u * (b[d] - a[d])).clamp(bounds[d].0, bounds[d].1)
                        })
                        .collect(),
                );
            }
            // Gaussian mutation whose step is the population's own spread
            // per gene times an adaptive factor, clamped to the bounds: steps
            // shrink as the population converges, which is what lets a GA
            // reach the precision of the thesis' Table 5-3.
            let spread: Vec<f64> = (0..dim)
                .map(|d| {
                    let m = pop.iter().map(|i| i.genes[d]).sum::<f64>() / n as f64;
                    let v = pop.iter().map(|i| (i.genes[d] - m).powi(2)).sum::<f64>() / n as f64;
                    v.sqrt().max(1e-15 * width[d].max(1.0))
                })
                .collect();
            for k in 0..(n_children - n_cross) {
                let p = &pop[parents[2 * n_cross + k]].genes;
                children.push(
                    (0..dim)
                        .map(|d| {
                            let z: f64 = StandardNormal.sample(&mut rng);
                            (p[d] + z * scale[s] * spread[d]).clamp(bounds[d].0, bounds[d].1)
                        })
                        .collect(),
                );
            }
            let fit = evaluate(f, &children);
            evaluations += children.len();
            pop.truncate(elite);
            pop.extend(children.into_iter().zip(fit).map(|(genes, fitness)| Individual { genes, fitness }));
            pop.sort_by(|a, b| a.fitness.total_cmp(&b.fitness));
            // Adapt the mutation step: shrink when the generation brought
            // nothing, grow back (up to the initial scale) when it did.
            scale[s] = if pop[0].fitness < prev_best {
                (scale[s] * 1.25).min(settings.mutation_scale)
            } else {
                (scale[s] * 0.8).max(1e-3)
            };
        }
        if settings.subpopulations > 1 && generation % settings.migration_interval == 0 {
            // Forward migration: the best of subpopulation i replace the
            // worst of subpopulation i+1 (MATLAB's default direction).
            let m = ((settings.migration_fraction * n as f64) as usize).clamp(1, n - 1);
            let migrants: Vec<Vec<Vec<f64>>> =
                pops.iter().map(|p| p[..m].iter().map(|i| i.genes.clone()).collect()).collect();
            let fits: Vec<Vec<f64>> =
                pops.iter().map(|p| p[..m].iter().map(|i| i.fitness).collect()).collect();
            let k = pops.len();
            for s in 0..k {
                let target = &mut pops[(s + 1) % k];
                for (j, (g, fv)) in migrants[s].iter().zip(&fits[s]).enumerate() {
                    target[n - 1 - j] = Individual { genes: g.clone(), fitness: *fv };
                }
                target.sort_by(|a, b| a.fitness.total_cmp(&b.fitness));
            }
        }
        let best = best_of(&pops);
        let count = (pops.len() * n) as f64;
        let mean = pops.iter().flatten().map(|i| i.fitness).filter(|x| x.is_finite()).sum::<f64>() / count;
        let stats = GenerationStats { generation, best, mean };
        on_generation(&stats);
        trace.push(stats);
        best_history.push(best);
        if best_history.len() > settings.stall_generations {
            let old = best_history[best_history.len() - 1 - settings.stall_generations];
            let rel = (old - best) / old.abs().max(f64::MIN_POSITIVE);
            if rel <= settings.function_tolerance || best == 0.0 && old == 0.0 {
                stopped_by = StopReason::Stall;
                break;
            }
        }
    }
    let winner = pops
        .iter()
        .map(|p| &p[0])
        .min_by(|a, b| a.fitness.total_cmp(&b.fitness))
        .expect("at least one subpopulation");
    Ok(GaResult {
        best: winner.genes.clone(),
        best_fitness: winner.fitness,
        generations: generation,
        evaluations,
        stopped_by,
        trace,
        settings: *settings,
    })
}

/// Monte-Carlo estimate of thesis Eq. 5.8: the mean of `runs` GA results
/// with seeds `seed, seed+1, …`.
///
/// # Errors
/// As [`minimize`].
pub fn monte_carlo_mean<F>(
    f: &F,
    bounds: &[(f64, f64)],
    settings: &GaSettings,
    runs: usize,
) -> Result<(Vec<f64>, Vec<GaResult>), GaError>
where
    F: Fn(&[f64]) -> f64 + Sync,
{
    let mut results = Vec::with_capacity(runs);
    for k in 0..runs {
        let s = GaSettings { seed: settings.seed.wrapping_add(k as u64), ..*settings };
        results.push(minimize(f, bounds, &s, |_| {})?);
    }
    let dim = bounds.len();
    let mean =
        (0..dim).map(|d| results.iter().map(|r| r.best[d]).sum::<f64>() / runs.max(1) as f64).collect();
    Ok((mean, results))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sphere(x: &[f64]) -> f64 {
        x.iter().enumerate().map(|(i, v)| (v - i as f64 * 0.5).powi(2)).sum()
    }

    #[test]
    fn finds_minimum_and_is_reproducible() {
        let b = vec![(-10.0, 10.0); 4];
        let s = GaSettings { population: 100, generations: 200, ..Default::default() };
        let a = minimize(&sphere, &b, &s, |_| {}).unwrap();
        assert!(a.best_fitness < 1e-10, "{}", a.best_fitness);
        let again = minimize(&sphere, &b, &s, |_| {}).unwrap();
        assert_eq!(a.best, again.best);
        let other = minimize(&sphere, &b, &GaSettings { seed: 1, ..s }, |_| {}).unwrap();
        assert_ne!(a.best, other.best);
        assert_eq!(a.trace.len(), 200);
        assert!(a.trace.windows(2).all(|w| w[1].best <= w[0].best), "elitism keeps the best");
    }

    #[test]
    fn stall_limit_stops_early() {
        let flat = |_: &[f64]| 1.0;
        let s = GaSettings { population: 10, generations: 500, stall_generations: 5, ..Default::default() };
        let r = minimize(&flat, &[(0.0, 1.0)], &s, |_| {}).unwrap();
        assert_eq!(r.stopped_by, StopReason::Stall);
        assert_eq!(r.generations, 5);
    }

    #[test]
    fn migration_and_bad_bounds() {
        let b = vec![(-5.0, 5.0); 3];
        let s = GaSettings { population: 40, generations: 100, subpopulations: 3, ..Default::default() };
        assert!(minimize(&sphere, &b, &s, |_| {}).unwrap().best_fitness < 1e-6);
        assert!(matches!(
            minimize(&sphere, &[(1.0, 0.0)], &s, |_| {}),
            Err(GaError::InvalidBound { index: 0, .. })
        ));
        assert!(minimize(&sphere, &[(f64::NAN, 0.0)], &s, |_| {}).is_err());
        let nan = |_: &[f64]| f64::NAN;
        assert!(minimize(&nan, &b, &s, |_| {}).unwrap().best_fitness.is_infinite());
    }
}
