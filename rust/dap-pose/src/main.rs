//! `dap-pose`: the deployment binary.
//!
//!     dap-pose inspect WEIGHTS [--tensors]    config and tensor summary of an export
//!     dap-pose run --weights W --input IN --output POSES.txt [...]
//!                                             poses from a recording or KITTI sequence
//!                                             (docs/STREAMS.md, "dap-pose run")

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};
use dap_runtime::{DapPose, Weights};

/// `println!` that ends the process quietly (exit 0) when stdout is closed, as by
/// `dap-pose inspect MODEL | head`: the reader has what it wanted, and a panic with a
/// backtrace would be the wrong answer. Other write errors: one line on stderr, exit 1.
macro_rules! say {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        if let Err(e) = writeln!(std::io::stdout().lock(), $($arg)*) {
            crate::output_failed("stdout", &e);
        }
    }};
}

/// `eprintln!` / `eprint!` that never panic: with stderr closed a message is dropped and
/// the command goes on to its own exit code (an error stays an error).
macro_rules! tell {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stderr().lock(), $($arg)*);
    }};
}
macro_rules! tell_raw {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = write!(std::io::stderr().lock(), $($arg)*);
    }};
}

/// What `say!` does when a write to stdout fails.
pub(crate) fn output_failed(stream: &str, e: &std::io::Error) -> ! {
    if e.kind() == std::io::ErrorKind::BrokenPipe {
        std::process::exit(0);
    }
    tell!("error: writing to {stream}: {e}");
    std::process::exit(1);
}

mod run;

#[derive(Parser, Debug)]
#[command(name = "dap-pose", version, about = "DAP-Pose runtime: deep visual-inertial-GNSS pose estimation")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Show the config and a tensor summary of a weights file (python -m dap.export) and
    /// check that this runtime can build the model from it.
    Inspect(InspectArgs),
    /// Estimate poses from an MCAP recording or a KITTI sequence folder with the stream
    /// engine: one pose per camera frame, optional JSON-lines log and PoseStamped MCAP.
    Run(Box<run::RunArgs>),
}

#[derive(Args, Debug)]
struct InspectArgs {
    /// The weights file (model.safetensors written by `python -m dap.export`).
    weights: PathBuf,
    /// Also list every tensor (name, dtype, shape).
    #[arg(long)]
    tensors: bool,
    /// Print the config with its `_doc` comment keys.
    #[arg(long)]
    with_comments: bool,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match cli.command {
        Command::Inspect(args) => inspect(&args),
        Command::Run(args) => run::run(&args),
    }
}

/// Bytes per element of a safetensors dtype name.
fn dtype_size(dtype: &str) -> usize {
    match dtype {
        "F64" | "I64" | "U64" => 8,
        "F32" | "I32" | "U32" => 4,
        "F16" | "BF16" | "I16" | "U16" => 2,
        _ => 1,
    }
}

/// BatchNorm statistics and counters: state_dict buffers, not parameters.
fn is_buffer(name: &str) -> bool {
    name.ends_with(".running_mean") || name.ends_with(".running_var") || name.ends_with(".num_batches_tracked")
}

fn thousands(n: usize) -> String {
    let s = n.to_string();
    let mut out = String::new();
    for (i, c) in s.chars().enumerate() {
        if i > 0 && (s.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(c);
    }
    out
}

fn human_bytes(n: usize) -> String {
    let (v, unit) = match n {
        n if n >= 1 << 30 => (n as f64 / (1u64 << 30) as f64, "GiB"),
        n if n >= 1 << 20 => (n as f64 / (1u64 << 20) as f64, "MiB"),
        n if n >= 1 << 10 => (n as f64 / 1024.0, "KiB"),
        n => return format!("{n} B"),
    };
    format!("{v:.1} {unit}")
}

fn strip_comments(v: &serde_json::Value) -> serde_json::Value {
    match v {
        serde_json::Value::Object(m) => {
            serde_json::Value::Object(m.iter().filter(|(k, _)| !k.starts_with('_')).map(|(k, v)| (k.clone(), strip_comments(v))).collect())
        }
        other => other.clone(),
    }
}

fn inspect(args: &InspectArgs) -> ExitCode {
    let path: &Path = &args.weights;
    let weights = match Weights::open(path) {
        Ok(w) => w,
        Err(e) => {
            tell!("error: {e}");
            return ExitCode::FAILURE;
        }
    };
    let file_len = std::fs::metadata(path).map(|m| m.len() as usize).unwrap_or(0);
    let meta = weights.metadata().cloned().unwrap_or_default();
    say!("weights:  {} ({} bytes)", path.display(), thousands(file_len));
    say!("format:   {} version {}", meta.get("format").map_or("?", String::as_str), weights.version().unwrap_or("?"));
    for key in ["source", "git_commit"] {
        if let Some(v) = meta.get(key) {
            say!("{:<9} {v}", format!("{key}:"));
        }
    }
    if let Some(cfg) = weights.config() {
        let shown = if args.with_comments { cfg.clone() } else { strip_comments(cfg) };
        let note = if args.with_comments { "" } else { " (comment keys \"_*\" left out; --with-comments shows them)" };
        say!("config{note}:");
        match &shown {
            serde_json::Value::Object(m) => {
                for (k, v) in m {
                    say!("  {k}: {v}");
                }
            }
            other => say!("  {other}"),
        }
    }

    let names = weights.names();
    let (mut values, mut params, mut bytes) = (0usize, 0usize, 0usize);
    let mut dtypes: BTreeMap<String, usize> = BTreeMap::new();
    // per top-level module: (tensors, parameters, bytes)
    let mut modules: BTreeMap<String, (usize, usize, usize)> = BTreeMap::new();
    for name in &names {
        let shape = weights.shape_of(name).unwrap_or(&[]);
        let dtype = weights.dtype_of(name).unwrap_or_default();
        let numel: usize = shape.iter().product();
        let size = numel * dtype_size(&dtype);
        values += numel;
        bytes += size;
        *dtypes.entry(dtype).or_default() += 1;
        let top = name.split('.').next().unwrap_or(name).to_string();
        let m = modules.entry(top).or_default();
        m.0 += 1;
        m.2 += size;
        if !is_buffer(name) {
            params += numel;
            m.1 += numel;
        }
    }
    let dtype_list: Vec<String> = dtypes.iter().map(|(d, n)| format!("{d} {n}")).collect();
    say!("tensors:  {} ({})", thousands(names.len()), dtype_list.join(", "));
    say!(
        "values:   {} = {} parameters + {} BatchNorm running statistics",
        thousands(values),
        thousands(params),
        thousands(values - params)
    );
    say!("data:     {} bytes ({})", thousands(bytes), human_bytes(bytes));
    say!("modules:");
    for (m, (t, p, b)) in &modules {
        say!("  {m:<10} {:>5} tensors {:>13} parameters {:>10}", t, thousands(*p), human_bytes(*b));
    }
    if args.tensors {
        say!("tensor list:");
        for name in &names {
            let shape = weights.shape_of(name).unwrap_or(&[]);
            say!("  {name:<60} {:<4} {shape:?}", weights.dtype_of(name).unwrap_or_default());
        }
    }
    match DapPose::from_weights(&weights) {
        Ok(model) => {
            let c = &model.config;
            say!(
                "model:    ok: {} {} {}x{}, S = {} frames, J = {} shifts ({}..{}), DTA {}",
                c.name,
                c.modalities.as_str(),
                c.image_height,
                c.image_width,
                c.seq_len,
                c.n_candidates(),
                c.offset_min,
                c.offset_max,
                if c.use_dta { "on" } else { "off" }
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            say!("model:    FAILED, this runtime cannot build the model from the file:");
            say!("{e}");
            ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    #[test]
    fn cli_is_consistent() {
        Cli::command().debug_assert();
        let cli = Cli::try_parse_from(["dap-pose", "inspect", "m.safetensors", "--tensors"]).unwrap();
        let Command::Inspect(a) = cli.command else { panic!("inspect expected") };
        assert!(a.tensors && a.weights == Path::new("m.safetensors"));
        assert!(Cli::try_parse_from(["dap-pose", "inspect"]).is_err());
        let cli = Cli::try_parse_from([
            "dap-pose", "run", "--weights", "m.safetensors", "--input", "in.mcap", "--output", "p.txt", "--format", "tum",
            "--offset-mode", "robust", "--offset-window", "20", "--threads", "2", "--quiet",
        ])
        .unwrap();
        let Command::Run(r) = cli.command else { panic!("run expected") };
        assert_eq!(r.format, run::FormatArg::Tum);
        assert_eq!(r.offset_mode, run::OffsetModeArg::Robust);
        assert_eq!((r.offset_window, r.threads, r.quiet), (20, Some(2), true));
        assert_eq!(r.lookahead, run::LookaheadArg::Exact);
        assert!(Cli::try_parse_from(["dap-pose", "run", "--weights", "m", "--input", "i"]).is_err());
        let neg = Cli::try_parse_from(["dap-pose", "run", "--weights", "m", "--input", "d", "--output", "o", "--imu-delay", "-0.1"]);
        assert!(neg.is_ok());
    }

    #[test]
    fn formatting() {
        assert_eq!(thousands(1234567), "1,234,567");
        assert_eq!(thousands(12), "12");
        assert_eq!(human_bytes(2048), "2.0 KiB");
    }

    #[test]
    fn inspect_fixture() {
        let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/model_tiny_vig.safetensors");
        let code = inspect(&InspectArgs { weights: p, tensors: false, with_comments: false });
        assert_eq!(code, ExitCode::SUCCESS);
        let bad = inspect(&InspectArgs { weights: "/nonexistent.safetensors".into(), tensors: false, with_comments: false });
        assert_eq!(bad, ExitCode::FAILURE);
    }
}
