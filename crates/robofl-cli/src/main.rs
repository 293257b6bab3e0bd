//! `robofl`: federated expert assembly of world-action models. The argument definitions
//! and dispatch; each command lives in `commands/`.

use anyhow::Result;
use clap::{Parser, Subcommand};

mod commands;

use commands::{
    certs, client, comm, convert, dataset, evaluate, parity, peft, probe, serve, server, simulation, training,
};

#[derive(Parser)]
#[command(name = "robofl", version, about = "Federated expert assembly of world-action models")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run a whole federation in one process — every method side by side — and print
    /// closed-loop success per method and family, MiB per round and wall time.
    Simulate(simulation::SimulateArgs),
    /// Communication and resource accounting per client and round.
    Comm(comm::CommArgs),
    /// Convert a server MoE checkpoint into the global adapter and every client's
    /// personalized adapter, offline.
    Convert(convert::ConvertArgs),
    /// Pretrain a base model with every weight trainable on the built-in suite.
    Pretrain(training::PretrainArgs),
    /// Centralized adapter training on a frozen base.
    Train(training::TrainArgs),
    /// Closed-loop success per task on held-out seeds.
    Eval(evaluate::EvalArgs),
    /// List the built-in task suite.
    Tasks,
    /// Create a federation's TLS credentials: a CA, the server's certificate and one
    /// certificate per client slot (its Common Name names the slot).
    Certs(certs::CertsArgs),
    /// Run the server of a networked federation: the same round engine and strategy as
    /// `simulate`, its clients pulling rounds over gRPC with mutual TLS.
    Server(server::ServerArgs),
    /// Run one client of a networked federation against `robofl server`.
    Client(client::ClientArgs),
    /// Serve a checkpoint as an openpi-compatible policy server (websocket, msgpack with
    /// numpy arrays): `openpi_client.websocket_client_policy.WebsocketClientPolicy`
    /// connects to it unmodified.
    Serve(serve::ServeArgs),
    /// Run an upstream InternVLA-A1 checkpoint through robofl's port on given inputs and
    /// write every named intermediate; with --expected, compare them with upstream's.
    Parity(parity::ParityArgs),
    /// Write a trained InternVLA-A1 adapter, or every expert of a MoSAIC checkpoint, as
    /// PEFT adapter directories in upstream module names.
    Export(peft::ExportArgs),
    /// Read a PEFT LoRA adapter made for upstream InternVLA-A1 into a robofl adapter file.
    Import(peft::ImportArgs),
    /// What a run's server MoE routers do: expert usage by task owner per layer and path.
    Probe(probe::ProbeArgs),
    /// Look into a LeRobot dataset: `info` (features, codecs, episodes, tasks) and
    /// `frames` (an episode's camera frames as PNG, as the reader decodes them).
    Dataset(dataset::DatasetArgs),
}

fn main() {
    if let Err(e) = run(Cli::parse()) {
        let mut msg = e.to_string();
        for cause in e.chain().skip(1) {
            // thiserror's transparent and `{0}` wrappers repeat their source's text.
            let cause = cause.to_string();
            if !msg.contains(&cause) {
                msg.push_str(": ");
                msg.push_str(&cause);
            }
        }
        eprintln!("robofl: {msg}");
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Simulate(args) => simulation::simulate(args),
        Command::Dataset(args) => dataset::dataset(args),
        Command::Comm(args) => comm::comm(args),
        Command::Convert(args) => convert::convert(args),
        Command::Pretrain(args) => training::pretrain(args),
        Command::Train(args) => training::train(args),
        Command::Eval(args) => evaluate::eval(args),
        Command::Tasks => {
            evaluate::tasks();
            Ok(())
        }
        Command::Certs(args) => certs::certs(args),
        Command::Server(args) => server::server(args),
        Command::Client(args) => client::client(args),
        Command::Serve(args) => serve::serve(args),
        Command::Parity(args) => parity::parity(args),
        Command::Export(args) => peft::export(args),
        Command::Import(args) => peft::import(args),
        Command::Probe(args) => probe::probe(args),
    }
}
