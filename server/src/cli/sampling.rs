//! `fibvla sampling`: a sampling scheme's offsets, its coincidence counts and
//! the reuse plan of Fibonacci recurrent inference for an execute horizon.

use anyhow::Result;
use clap::{Args, ValueEnum};
use fibvla::temporal::{sampling::SamplingScheme, Schedule};
use serde_json::json;

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum SchemeName {
    Fibonacci,
    Logarithmic,
    LongShort,
    Dense,
    None,
}

#[derive(Debug, Args)]
pub struct SamplingArgs {
    /// The sampling scheme.
    #[arg(long, value_enum, default_value = "fibonacci")]
    pub scheme: SchemeName,
    /// Number of offsets (fibonacci, logarithmic).
    #[arg(long, default_value_t = 8)]
    pub n: usize,
    /// Logarithmic: minimum interval q_min.
    #[arg(long, default_value_t = 1.0)]
    pub q_min: f64,
    /// Logarithmic: growth rate r (> 1).
    #[arg(long, default_value_t = 1.7)]
    pub r: f64,
    /// Logarithmic: accept a set that violates the sparse constraint.
    #[arg(long)]
    pub allow_violation: bool,
    /// Long-short: dense recent steps 1..=short.
    #[arg(long, default_value_t = 4)]
    pub short: u32,
    /// Long-short: stride of the long-range part.
    #[arg(long, default_value_t = 8)]
    pub stride: u32,
    /// Long-short: number of long-range offsets.
    #[arg(long, default_value_t = 4)]
    pub long: u32,
    /// Dense: window length.
    #[arg(long, default_value_t = 10)]
    pub window: u32,
    /// L: actions executed per chunk (the request interval).
    #[arg(long, default_value_t = 3)]
    pub execute_steps: u32,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
}

impl SamplingArgs {
    pub fn scheme(&self) -> SamplingScheme {
        match self.scheme {
            SchemeName::Fibonacci => SamplingScheme::Fibonacci { n: self.n },
            SchemeName::Logarithmic => SamplingScheme::Logarithmic {
                q_min: self.q_min,
                r: self.r,
                n: self.n,
                allow_violation: self.allow_violation,
            },
            SchemeName::LongShort => SamplingScheme::LongShort {
                short: self.short,
                stride: self.stride,
                long: self.long,
            },
            SchemeName::Dense => SamplingScheme::Dense {
                window: self.window,
            },
            SchemeName::None => SamplingScheme::None,
        }
    }
}

pub fn run(args: SamplingArgs) -> Result<()> {
    if args.execute_steps == 0 {
        anyhow::bail!("--execute-steps must be at least 1");
    }
    let scheme = args.scheme();
    let set = scheme.build()?;
    let schedule = Schedule::new(set.clone(), args.execute_steps, 0);
    let coincidence: serde_json::Map<String, serde_json::Value> = set
        .offsets()
        .iter()
        .map(|&d| (d.to_string(), json!(set.coincidence(d))))
        .collect();
    // Frames per camera held at steady state under the retention rule.
    let t = 10 * (set.max_offset() as u64 + args.execute_steps as u64);
    let held = (t.saturating_sub(set.max_offset() as u64)..=t)
        .filter(|&tau| {
            schedule
                .last_needed(tau, Some(tau + 1))
                .is_some_and(|last| last >= t)
        })
        .count();
    let never = (t..t + args.execute_steps as u64)
        .filter(|&tau| schedule.last_needed(tau, Some(tau + 1)).is_none())
        .count();
    let out = json!({
        "scheme": scheme.name(),
        "offsets": set.offsets(),
        "sparse_constraint_ok": set.sparse_constraint_ok(),
        "max_coincidence": set.max_coincidence(),
        "coincidence": coincidence,
        "execute_steps": args.execute_steps,
        "execute_steps_in_k": set.offsets().contains(&args.execute_steps),
        "reused_from_previous": schedule.reused_from_previous(),
        "new_frames_per_request": schedule.new_frames_per_request(),
        "frames_held_per_camera": held,
        "frames_never_decoded_per_request": never,
    });
    if args.json {
        println!("{}", serde_json::to_string(&out)?);
        return Ok(());
    }
    println!("scheme                 {}", scheme.name());
    println!("offsets K              {:?}", set.offsets());
    println!(
        "sparse constraint      {}",
        if set.sparse_constraint_ok() {
            "holds"
        } else {
            "violated"
        }
    );
    println!("max H(Δ) over K        {}", set.max_coincidence());
    println!(
        "execute steps L        {}{}",
        args.execute_steps,
        if set.offsets().contains(&args.execute_steps) {
            " (in K)"
        } else {
            ""
        }
    );
    println!(
        "reused from previous   {} frames per camera (H(L))",
        schedule.reused_from_previous()
    );
    println!(
        "new per request        {} frames per camera (|{{k mod L}}|)",
        schedule.new_frames_per_request()
    );
    println!("held per camera        {held} frames at steady state");
    println!(
        "never decoded          {never} of every {} frames",
        args.execute_steps
    );
    Ok(())
}
