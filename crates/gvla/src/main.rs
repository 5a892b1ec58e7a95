//! The governor-vla command line: simulate, train, score, govern, evaluate, serve and run the whole demo.

use clap::{Parser, Subcommand};

mod bounds;
mod closed_loop_plots;
mod cmd_closed_loop;
mod cmd_data;
mod cmd_demo;
mod cmd_eval;
mod cmd_governor;
mod cmd_latent;
mod cmd_policy;
mod cmd_score;
mod cmd_serve;
mod cmd_sim;
mod cmd_train;
mod demo;
mod overlay;
mod pipe;
mod progress;

// The default allocator costs 25–50% of training throughput (shared/notes).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(
    name = "gvla",
    version,
    about = "GovernorVLA: think fast on mundane decisions, slow where the base policy is about to fail"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Generate driving scenes and their decision dataset with the built-in simulator.
    Sim(cmd_sim::Args),
    /// Import, inspect and summarise decision datasets.
    Data(cmd_data::Args),
    /// Train the fast base policy or the slow reasoning policy.
    Train(cmd_train::Args),
    /// Score a decision dataset with a policy into a scored-decisions table.
    Score(cmd_score::Args),
    /// Train and calibrate the governor.
    Governor(cmd_governor::Args),
    /// Evaluate every routing strategy (Table I, Fig. 2).
    Eval(cmd_eval::Args),
    /// Serve the hybrid policy over HTTP.
    Serve(cmd_serve::Args),
    /// Drive the policy in the simulator in closed loop and score every strategy.
    ClosedLoop(cmd_closed_loop::Args),
    /// The verbalised reasoning of latent decisions (the student's verbalizer V_ψ).
    Explain(cmd_latent::ExplainArgs),
    /// Run the whole GovernorVLA loop on the embedded default.
    Demo(cmd_demo::Args),
    /// Check a real checkpoint (`qwen3vl:DIR`) against its reference: inspect, bench.
    Policy(cmd_policy::Args),
}

fn main() -> anyhow::Result<()> {
    // candle hands every elementwise op of ≥ 64 Ki elements to its own pool of pinned,
    // spin-waiting threads. Training already keeps the cores busy with one batch shard
    // each (`TrainConfig::grad_shards`), and the two contend for them: measured on this
    // 2-core machine, the full preset's step ran at 106–127 samples/s with two shards
    // against 245 with that pool at one thread (BENCHMARKS.md). One thread there leaves
    // the cores to the shards; the matmuls keep their own (rayon) threads. A value the
    // user sets wins. Set before anything else runs: no other thread reads the
    // environment yet.
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
    pipe::exit_quietly_on_broken_pipe();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Sim(a) => cmd_sim::run(a),
        Command::Data(a) => cmd_data::run(a),
        Command::Train(a) => cmd_train::run(a),
        Command::Score(a) => cmd_score::run(a),
        Command::Governor(a) => cmd_governor::run(a),
        Command::Eval(a) => cmd_eval::run(a),
        Command::Serve(a) => cmd_serve::run(a),
        Command::ClosedLoop(a) => cmd_closed_loop::run(a),
        Command::Demo(a) => cmd_demo::run(a),
        Command::Explain(a) => cmd_latent::explain(&a),
        Command::Policy(a) => cmd_policy::run(a),
    }
}
