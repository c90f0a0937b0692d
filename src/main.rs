//! The `hint` command line.

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "hint",
    version,
    about = "HINT: autoregressive multi-human motion generation in pure Rust"
)]
struct Cli {
    /// Rayon worker threads (default: all cores).
    #[arg(long, global = true)]
    threads: Option<usize>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Report the build: version, features, threads, SIMD level detected.
    Info,
    /// Motion data: inspect datasets, convert between BVH and InterHuman layouts.
    #[command(subcommand)]
    Data(hint::hint::data_cli::DataCommand),
    /// The text encoder (all-MiniLM-L6-v2): fetch its weights, encode captions.
    Text(hint::hint::text::cli::TextArgs),
    /// Train a model (`hint train vae`, `hint train diffusion`).
    #[command(subcommand)]
    Train(hint::hint::train_vae::TrainCommand),
    /// Evaluate a model (`hint eval vae`).
    #[command(subcommand)]
    Eval(hint::hint::eval_vae::EvalCommand),
    /// Generate N-person motion from text with a trained denoiser and VAE.
    Generate(hint::hint::generate_cli::GenerateArgs),
    /// Motion statistics of generated scenes and datasets: root height, bone drift,
    /// foot sliding, inter-person penetration.
    Stats(hint::hint::motion_stats_cli::StatsArgs),
    /// Measure speed and peak memory (issue 8), optionally beside PyTorch (`--torch`).
    Bench(hint::hint::bench::BenchArgs),
}

fn simd_level() -> &'static str {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f") {
            return "avx512f";
        }
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            return "avx2+fma";
        }
        if std::is_x86_feature_detected!("sse2") {
            return "sse2";
        }
    }
    "scalar"
}

fn run(cli: Cli) -> Result<(), String> {
    match cli.command {
        Command::Text(args) => hint::hint::text::cli::run(args),
        Command::Info => {
            println!("hint {}", env!("CARGO_PKG_VERSION"));
            let features: Vec<&str> = Vec::new();
            println!(
                "features: {}",
                if features.is_empty() {
                    "none".to_string()
                } else {
                    features.join(", ")
                }
            );
            println!("threads: {}", rayon::current_num_threads());
            println!("simd: {}", simd_level());
            println!(
                "profile: {}",
                if cfg!(debug_assertions) {
                    "debug"
                } else {
                    "release"
                }
            );
            Ok(())
        }
        Command::Data(cmd) => hint::hint::data_cli::run(cmd),
        Command::Train(cmd) => hint::hint::train_vae::run(cmd),
        Command::Eval(cmd) => hint::hint::eval_vae::run(cmd),
        Command::Generate(args) => hint::hint::generate_cli::run(args),
        Command::Stats(args) => hint::hint::motion_stats_cli::run(args),
        Command::Bench(args) => hint::hint::bench::run(args),
    }
}

fn main() {
    let cli = Cli::parse();
    hint::tensor::malloc::tune_for_reuse();
    let mut builder = rayon::ThreadPoolBuilder::new();
    if let Some(t) = cli.threads {
        builder = builder.num_threads(t);
    }
    // Enter the pool once, at the top: every GEMM split then runs on warm workers.
    let pool = match builder.build() {
        Ok(p) => p,
        Err(e) => {
            eprintln!(
                "error: cannot start {} worker threads: {e}",
                cli.threads.unwrap_or(0)
            );
            std::process::exit(2);
        }
    };
    if let Err(e) = pool.install(|| run(cli)) {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
