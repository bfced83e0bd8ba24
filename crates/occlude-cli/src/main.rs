//! `occlude`: run the reconstruction pipeline on the built-in demo scene or on a
//! dataset, render synthetic datasets, and evaluate meshes against ground truth.

mod args;
mod bench;
mod bench_ingest;
mod demo;
mod ghosts;
mod plot;
mod preview;
mod query;
mod realtime;
mod reconstruct;
mod render;
mod report;
mod serve;
mod simulate;
mod stream;

use clap::{Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(
    name = "occlude",
    version,
    about = "Real-time TSDF reconstruction: depth frames and point clouds in, a live mesh out."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Reconstruct the built-in synthetic room from a simulated stereo walk-through and
    /// compare with its ground truth. Needs nothing outside the repository.
    Demo(demo::DemoArgs),
    /// Reconstruct a dataset folder (7-Scenes, Replica, ICL-NUIM or TUM layout).
    Reconstruct(reconstruct::ReconstructArgs),
    /// Render a dataset folder (Replica layout) of noise-free depth from a ground-truth mesh.
    Simulate(simulate::SimulateArgs),
    /// Measure a mesh file against a ground-truth mesh and the views of a dataset folder.
    Eval(simulate::EvalArgs),
    /// Run the benchmark scenarios (JSON, optional Open3D side by side, HTML report).
    Bench(bench::BenchArgs),
    /// Stream the live room reconstruction to a browser viewer over WebSocket (or, with
    /// --ingest, the map devices stream to it).
    Serve(serve::ServeArgs),
    /// Replay a dataset to `occlude serve --ingest` as one or more devices.
    Stream(stream::StreamArgs),
    /// AR occlusion: scan the room, render holograms hidden by the reconstruction (optical
    /// and video see-through, masks, debug views) and measure occlusion correctness.
    Render(render::RenderArgs),
    /// Hit tests and signed distances against a saved map file, as JSON.
    Query(query::QueryArgs),
}

fn main() {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Demo(a) => demo::run(a),
        Command::Reconstruct(a) => reconstruct::run(a),
        Command::Simulate(a) => simulate::run(a),
        Command::Eval(a) => simulate::eval(a),
        Command::Bench(a) => bench::run(a),
        Command::Serve(a) => serve::run(a),
        Command::Stream(a) => stream::run(a),
        Command::Render(a) => render::run(a),
        Command::Query(a) => query::run(a),
    };
    if let Err(e) = result {
        eprintln!("error: {e}");
        for cause in e.chain().skip(1) {
            eprintln!("  caused by: {cause}");
        }
        std::process::exit(1);
    }
}
