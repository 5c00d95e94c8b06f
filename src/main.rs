//! The `upose3d` binary: `serve` runs the HTTP server.

use clap::{Parser, Subcommand};

use upose3d::config::ServeConfig;
use upose3d::telemetry::init_logging;

#[derive(Parser)]
#[command(
    name = "upose3d",
    version,
    about = "Multi-view 3D human pose estimation with uncertainty (UPose3D)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the HTTP inference server (a flag given twice: the last one wins).
    #[command(args_override_self = true)]
    Serve(ServeConfig),
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Serve(config) => {
            init_logging(config.log_format);
            let runtime = tokio::runtime::Builder::new_multi_thread()
                .enable_all()
                .build()?;
            runtime.block_on(upose3d::server::serve(config))?;
        }
    }
    Ok(())
}
