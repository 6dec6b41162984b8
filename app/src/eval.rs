//! `foresight eval`: a policy's success rate on a simulated task, measured
//! so that the machine does not change it. The setup is run headless with
//! the policy in charge from the first step, the sim in lockstep (no
//! physics step without a fresh command, so inference time never passes in
//! simulated time), a fresh policy state every episode, and seeds of its own,
//! clear of the ones demonstrations are recorded with (`sim.seed`, 0 in the
//! shipped setups). The derived setup is written beside the run's other
//! files and is what every node reads.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;

use crate::launcher::{self, RunArgs};
use crate::report::{EvalReport, SeedSpan};

/// First evaluation seed unless `--seed` says otherwise: far above the
/// seeds of recorded demonstrations (0, 1, …).
pub const EVAL_SEED: u32 = 100_000;

#[derive(Args, Debug)]
pub struct EvalArgs {
    /// A simulated setup (with [sim]), e.g. assets/setups/sim-transfer-cube.toml.
    #[arg(long)]
    pub setup: PathBuf,
    /// The policy checkpoint directory.
    #[arg(long)]
    pub policy: PathBuf,
    #[arg(long, default_value_t = 50)]
    pub episodes: u32,
    /// Seed of the first episode; episode i uses seed + i.
    #[arg(long, default_value_t = EVAL_SEED)]
    pub seed: u32,
    #[arg(long)]
    pub report: Option<PathBuf>,
    #[arg(long)]
    pub rrd: Option<PathBuf>,
    /// Decode imagined codes with this tokenizer (default: `<policy>/tokenizer`, if there is one).
    #[arg(long)]
    pub tokenizer: Option<PathBuf>,
    /// ACT's temporal ensembling with this k (ACT: 0.01) instead of open-loop chunks.
    #[arg(long, conflicts_with = "execute_actions")]
    pub temporal_ensemble: Option<f64>,
    /// Open loop: execute this many actions of each chunk (default: all of it).
    #[arg(long)]
    pub execute_actions: Option<usize>,
    /// Imaginations per simulated second (0: none); default: the setup's `[policy]`, else 0.5.
    #[arg(long)]
    pub imagine_hz: Option<f64>,
    /// The decoder's products in this precision (f32, or bf16 on CPUs with
    /// AVX512-BF16); default: the checkpoint's own.
    #[arg(long)]
    pub precision: Option<foresight_core::policy::Precision>,
    /// Evaluate even on seeds the checkpoint's demonstrations used: a
    /// diagnostic (a policy that fails on its own scenes underfits), never a
    /// score; the report counts those seeds.
    #[arg(long)]
    pub on_training_seeds: bool,
}

/// The seeds of the checkpoint's demonstrations, and how many of the
/// evaluation seeds `first..first + n` are among them. Unless `allow`, any
/// such seed is an error that names them, so a score is never taken on
/// scenes the policy saw.
fn check_seeds_unseen(policy: &Path, first: u32, n: u32, allow: bool) -> anyhow::Result<(Option<SeedSpan>, u32)> {
    let data = foresight_core::policy::checkpoint::read_training_data(policy)?;
    let Some(data) = data else {
        tracing::warn!(
            "{}: no training_data.json, so the demonstrations' seeds are unknown; evaluating from seed {first} regardless",
            policy.display()
        );
        return Ok((None, 0));
    };
    let eval = u64::from(first)..u64::from(first) + u64::from(n);
    let mut seen: Vec<u32> = data.sim_seeds.iter().copied().filter(|s| eval.contains(&u64::from(*s))).collect();
    seen.sort_unstable();
    seen.dedup();
    if !seen.is_empty() && allow {
        tracing::warn!(
            "{}: {} of this evaluation's seeds were in its training data ({}): a diagnostic, not a score",
            policy.display(),
            seen.len(),
            data.dataset
        );
    } else if !seen.is_empty() {
        let shown: Vec<String> = seen.iter().take(8).map(|s| s.to_string()).collect();
        anyhow::bail!(
            "{}: seeds {}{} of this evaluation were in its training data ({}); pick --seed above {} (or --on-training-seeds, to see how well it fits them)",
            policy.display(),
            shown.join(", "),
            if seen.len() > 8 { ", …" } else { "" },
            data.dataset,
            data.sim_seeds.iter().max().expect("not empty")
        );
    }
    let span = match (data.sim_seeds.iter().min(), data.sim_seeds.iter().max()) {
        (Some(&min), Some(&max)) => Some(SeedSpan { count: data.sim_seeds.len(), min, max }),
        _ => None,
    };
    Ok((span, seen.len() as u32))
}

pub fn run(args: &EvalArgs) -> anyhow::Result<ExitCode> {
    if args.episodes == 0 {
        anyhow::bail!("--episodes 0: nothing to evaluate");
    }
    if args.execute_actions == Some(0) {
        anyhow::bail!("--execute-actions 0: each chunk must run at least one action (absent: the whole chunk)");
    }
    if let Some(k) = args.temporal_ensemble.filter(|k| k.is_nan() || *k < 0.0 || k.is_infinite()) {
        anyhow::bail!("--temporal-ensemble {k}: the weights' exponent is 0 or more (ACT uses 0.01)");
    }
    let policy = std::path::absolute(&args.policy).with_context(|| format!("--policy {}", args.policy.display()))?;
    let config = foresight_core::policy::checkpoint::read_config(&policy)
        .with_context(|| format!("policy {}", policy.display()))?;
    // What the policy node will compute in on this machine.
    let precision = args.precision.unwrap_or(config.precision).effective();
    let (training_seeds, seeds_in_training) =
        check_seeds_unseen(&policy, args.seed, args.episodes, args.on_training_seeds)?;
    let text = std::fs::read_to_string(&args.setup)
        .with_context(|| format!("cannot read the setup file {}", args.setup.display()))?;
    // Parsed once as a setup, so its mistakes are reported with file:line.
    let original = foresight_runtime::setup::Setup::parse(&text, &args.setup)?;
    if original.sim.is_none() {
        anyhow::bail!("{}: eval needs a simulated setup ([sim]); this one has none", args.setup.display());
    }
    let name = format!("{}-eval", original.name());
    let dir = foresight_runtime::bus::run_dir(&name);
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let derived = dir.join("setup.toml");
    let table = eval_setup(&text, &args.setup, &name, &policy, args)?;
    std::fs::write(&derived, toml::to_string(&table)?)
        .with_context(|| format!("cannot write {}", derived.display()))?;
    // The derived file must be a valid setup too (it is what the nodes read).
    let setup = foresight_runtime::setup::Setup::load(&derived)?;
    let spec = setup.policy.as_ref().expect("eval_setup sets [policy]");
    let info = EvalReport {
        policy: policy.display().to_string(),
        setup: args.setup.display().to_string(),
        episodes: args.episodes,
        first_seed: args.seed,
        last_seed: args.seed.wrapping_add(args.episodes - 1),
        execution: spec.execution().describe(),
        lockstep: true,
        imagine_hz: spec.imagine_hz,
        precision: precision.name().to_string(),
        training_seeds,
        seeds_in_training,
    };
    tracing::info!(
        "evaluating {} on {}: {} episodes, seeds {}–{}, {}",
        info.policy,
        info.setup,
        info.episodes,
        info.first_seed,
        info.last_seed,
        info.execution
    );
    let run = RunArgs {
        setup: derived,
        headless: true,
        duration: None,
        report: args.report.clone(),
        rrd: args.rrd.clone(),
        episodes: Some(args.episodes),
        record: None,
        policy: None,
        tokenizer: None,
        control: None,
        screenshot: None,
    };
    launcher::run_with(&run, Some(info))
}

/// The setup as evaluated: its [sim] in lockstep from `--seed`, no leaders
/// or teleop pairs (the policy drives from the first step), its `[policy]`
/// replaced, paths made absolute (the file moves), and a stall limit that
/// a slow inference cannot trip (simulated time waits for it).
fn eval_setup(text: &str, path: &Path, name: &str, policy: &Path, args: &EvalArgs) -> anyhow::Result<toml::Table> {
    let mut t: toml::Table = toml::from_str(text).with_context(|| format!("{}", path.display()))?;
    let base = std::path::absolute(path.parent().unwrap_or(Path::new(".")))?;
    let old_policy = t.remove("policy").and_then(|p| p.as_table().cloned()).unwrap_or_default();
    t.insert("name".into(), name.into());
    t.remove("leader");
    t.remove("teleop");
    if let Some(dir) = t.get("calibration_dir").and_then(|d| d.as_str()) {
        let dir = base.join(dir).display().to_string();
        t.insert("calibration_dir".into(), dir.into());
    }
    let sim = t.get_mut("sim").and_then(|s| s.as_table_mut()).context("the setup has no [sim]")?;
    sim.insert("realtime".into(), false.into());
    sim.insert("seed".into(), i64::from(args.seed).into());
    let checks = t.entry("checks").or_insert_with(|| toml::Table::new().into());
    if let Some(c) = checks.as_table_mut() {
        let stall = c.get("stall_ms").and_then(|v| v.as_integer()).unwrap_or(0).max(600_000);
        c.insert("stall_ms".into(), stall.into());
        c.remove("max_tracking_error");
    }
    let mut p = toml::Table::new();
    p.insert("checkpoint".into(), policy.display().to_string().into());
    p.insert("start".into(), true.into());
    let imagine_hz = args.imagine_hz.or_else(|| old_policy.get("imagine_hz").and_then(|v| v.as_float()));
    if let Some(hz) = imagine_hz {
        p.insert("imagine_hz".into(), hz.into());
    }
    // The setup's own tokenizer belongs to its own policy: not carried over.
    if let Some(tok) = &args.tokenizer {
        p.insert("tokenizer".into(), std::path::absolute(tok)?.display().to_string().into());
    }
    if let Some(k) = args.temporal_ensemble {
        p.insert("temporal_ensemble".into(), k.into());
    }
    if let Some(n) = args.execute_actions {
        p.insert("execute_actions".into(), (n as i64).into());
    }
    if let Some(precision) = args.precision {
        p.insert("precision".into(), precision.name().into());
    }
    t.insert("policy".into(), p.into());
    Ok(t)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn checkpoint_trained_on(seeds: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("foresight-eval-seeds-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let data = format!(r#"{{"dataset": "demos", "episodes": 3, "sim_seeds": {seeds}}}"#);
        std::fs::write(dir.join("training_data.json"), data).unwrap();
        dir
    }

    #[test]
    fn training_seeds_are_refused_unless_asked_for_and_then_counted() {
        let dir = checkpoint_trained_on("[0, 7, 12]");
        let err = check_seeds_unseen(&dir, 5, 5, false).unwrap_err().to_string();
        assert!(err.contains("seeds 7 of this evaluation") && err.contains("--on-training-seeds"), "{err}");
        let (span, seen) = check_seeds_unseen(&dir, 0, 10, true).unwrap();
        assert_eq!(seen, 2);
        let span = span.unwrap();
        assert_eq!((span.count, span.min, span.max), (3, 0, 12));
        let (_, seen) = check_seeds_unseen(&dir, 13, 10, false).unwrap();
        assert_eq!(seen, 0);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
