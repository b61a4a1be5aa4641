//! `toolcal soak` (and the other evidence commands): thin callers of the
//! library's runs, a progress bar on a terminal, a summary on stdout.

use super::{Failure, Outcome};
use clap::Args;
use serde_json::json;
use std::path::PathBuf;
use toolcal::sim::soak::{self, plan::Tally, SoakOptions};

#[derive(Debug, Args)]
pub(crate) struct SoakArgs {
    /// Sessions to run.
    #[arg(long, default_value_t = 200)]
    sessions: u64,
    /// Seed of the scenarios (and of the digitizer noise).
    #[arg(long, default_value_t = 11)]
    seed: u64,
    /// Sessions at once, each against its own virtual controller.
    #[arg(long, default_value_t = 8)]
    concurrency: usize,
    /// Keep every session's log here (default: a temporary directory,
    /// removed, keeping only the logs of sessions with a loss).
    #[arg(long)]
    keep: Option<PathBuf>,
    /// Run only this session of the run (replay one scenario).
    #[arg(long)]
    only: Option<u64>,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

fn bar(len: u64) -> indicatif::ProgressBar {
    let pb = indicatif::ProgressBar::with_draw_target(Some(len), indicatif::ProgressDrawTarget::stderr());
    pb.set_style(
        indicatif::ProgressStyle::with_template("{elapsed_precise} [{bar:40}] {pos}/{len} {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    pb
}

pub(crate) fn run_soak(a: &SoakArgs) -> Result<Outcome, Failure> {
    let (work_dir, keep) = match &a.keep {
        Some(d) => (d.clone(), true),
        None => (std::env::temp_dir().join(format!("toolcal-soak-{}-{}", std::process::id(), a.seed)), false),
    };
    let opts = SoakOptions {
        sessions: a.sessions,
        seed: a.seed,
        concurrency: a.concurrency,
        work_dir: work_dir.clone(),
        keep,
        only: a.only,
    };
    let pb = bar(if a.only.is_some() { 1 } else { a.sessions });
    let progress = |t: &Tally| {
        pb.set_position(t.sessions);
        pb.set_message(format!("faults {} · losses {}", t.faults_injected, t.losses_counted()));
    };
    let started = std::time::Instant::now();
    let tally =
        super::runtime()?.block_on(soak::run(&opts, &progress)).map_err(|e| Failure::Other(e.into()))?;
    pb.finish_and_clear();
    let elapsed = started.elapsed().as_secs_f64();
    if !keep {
        // What is left is the logs of sessions with a loss: say where.
        let left = std::fs::read_dir(&work_dir).map(|d| d.count()).unwrap_or(0);
        if left == 0 {
            let _ = std::fs::remove_dir_all(&work_dir);
        }
    }
    if a.json {
        let mut v = serde_json::to_value(&tally).map_err(anyhow::Error::from)?;
        v["elapsed_s"] = json!((elapsed * 10.0).round() / 10.0);
        v["concurrency"] = json!(a.concurrency);
        v["clean"] = json!(tally.clean());
        println!("{}", serde_json::to_string_pretty(&v).map_err(anyhow::Error::from)?);
    } else {
        println!(
            "soak: seed {}, {} sessions in {elapsed:.1} s (concurrency {})",
            tally.seed, tally.sessions, a.concurrency
        );
        println!("  faults_injected      {}", tally.faults_injected);
        for (k, n) in &tally.faults_by_kind {
            println!("    {k:<24} {n}");
        }
        println!("  corrupted_tooldata   {}", tally.corrupted_tooldata);
        println!("  not_logged_out       {}", tally.not_logged_out);
        println!("  orphans_beyond_lost_answers {}", tally.orphans_beyond_lost_answers);
        println!("  mastership_left_held {}", tally.mastership_left_held);
        println!(
            "  (sessions_orphaned_by_lost_answers {}: opened by a request whose answer never arrived)",
            tally.sessions_orphaned_by_lost_answers
        );
        println!(
            "  mcap_unrecoverable   {}  ({} logs checked)",
            tally.mcap_unrecoverable, tally.logs_checked
        );
        println!("  outcomes");
        for (k, n) in &tally.outcomes {
            println!("    {k:<32} {n}");
        }
        for l in &tally.losses {
            println!("  LOSS {l}");
        }
    }
    if tally.clean() {
        Ok(Outcome::Success)
    } else {
        if !keep {
            eprintln!("the logs of the sessions with a loss are in {}", work_dir.display());
        }
        Err(Failure::Other(anyhow::anyhow!("the soak found losses (replay one with --only N --keep DIR)")))
    }
}

#[derive(Debug, Args)]
pub(crate) struct StudyArgs {
    /// Where the SVG plots, the CSV files and RESULTS.md go.
    #[arg(long, default_value = "study")]
    out: PathBuf,
    /// Seed of every trial.
    #[arg(long, default_value_t = 2015)]
    seed: u64,
    /// Trials as a fraction of the full run (0.1 for a quick look).
    #[arg(long, default_value_t = 1.0)]
    scale: f64,
    /// Run only these studies (circle_points, cylinder_points,
    /// partial_arcs, real_geometry, planning).
    #[arg(long = "only", value_delimiter = ',')]
    only: Vec<String>,
}

pub(crate) fn run_study(a: &StudyArgs) -> Result<Outcome, Failure> {
    use std::sync::atomic::{AtomicU64, Ordering};
    use toolcal::study::{self, StudyOptions, STUDIES};
    if !(a.scale > 0.0 && a.scale <= 10.0) {
        return Err(Failure::Usage(anyhow::anyhow!("--scale {}: expected a fraction in (0, 10]", a.scale)));
    }
    let ids: Vec<&str> = if a.only.is_empty() {
        STUDIES.to_vec()
    } else {
        let mut v = Vec::new();
        for o in &a.only {
            let id = STUDIES.iter().find(|s| **s == o.as_str()).ok_or_else(|| {
                Failure::Usage(anyhow::anyhow!(
                    "--only {o}: unknown study; expected one of {}",
                    STUDIES.join(", ")
                ))
            })?;
            v.push(*id);
        }
        v
    };
    std::fs::create_dir_all(&a.out)
        .map_err(|e| Failure::Other(anyhow::anyhow!("{}: {e}", a.out.display())))?;
    let opts = StudyOptions { seed: a.seed, scale: a.scale };
    let total: u64 = ids.iter().map(|id| study::work(id, &opts)).sum();
    let pb = bar(total);
    let done = AtomicU64::new(0);
    let tick = |n: u64| {
        let d = done.fetch_add(n, Ordering::Relaxed) + n;
        pb.set_position(d);
    };
    let started = std::time::Instant::now();
    let mut md = format!(
        "# Study results\n\nWritten by `toolcal study --seed {} --scale {}` ({} threads; {}). Do not edit: rerun the command.\n",
        a.seed,
        a.scale,
        rayon::current_num_threads(),
        toolcal::service::session::now_utc()
    );
    for id in &ids {
        pb.set_message(id.to_string());
        let t = std::time::Instant::now();
        let s = study::run(id, &opts, &tick)
            .ok_or_else(|| Failure::Usage(anyhow::anyhow!("unknown study {id}")))?;
        let secs = t.elapsed().as_secs_f64();
        let write = |name: String, text: &str| {
            let p = a.out.join(name);
            std::fs::write(&p, text)
                .map_err(|e| Failure::Other(anyhow::anyhow!("writing {}: {e}", p.display())))
        };
        write(format!("{id}.csv"), &s.csv)?;
        md.push_str(&format!("\n## {id}\n\n{} trials, {secs:.1} s.\n\n", s.trials));
        for f in &s.figures {
            write(format!("{}.svg", f.id), &study::plot::svg(f))?;
            md.push_str(&format!("![{}]({}.svg)\n\n", f.title, f.id));
        }
        for line in &s.findings {
            md.push_str(&format!("- {line}\n"));
        }
        md.push_str(&format!("\n{}\nData: [`{id}.csv`]({id}.csv).\n", s.tables));
        pb.suspend(|| {
            eprintln!("{id}: {} trials in {secs:.1} s", s.trials);
            for line in &s.findings {
                println!("{id}: {line}");
            }
        });
    }
    pb.finish_and_clear();
    let p = a.out.join("RESULTS.md");
    std::fs::write(&p, md).map_err(|e| Failure::Other(anyhow::anyhow!("writing {}: {e}", p.display())))?;
    eprintln!("wrote {} in {:.1} s", p.display(), started.elapsed().as_secs_f64());
    Ok(Outcome::Success)
}
