//! Bad values refused before any work starts: every config key and command-line flag
//! outside its range gets one line that names the file or flag, exit code 1 (clap's own
//! 2 for flags), no panic, and nothing written. Two identical runs write identical
//! bytes.

use std::path::{Path, PathBuf};

mod common;
use common::{robofl, tiny_federation};

/// `key = value` set in `section` (`""`: the top level) of the smoke-scale config.
fn mutated(section: &str, key: &str, value: &str) -> String {
    let mut current = String::new();
    let mut found = false;
    let lines: Vec<String> = tiny_federation(0, &["fedavg", "fedmoe", "mosaic-fard-pcea"], 1, "")
        .lines()
        .map(|l| {
            if l.starts_with('[') {
                current = l.trim_matches(|c| c == '[' || c == ']').to_string();
            }
            if current == section && l.split(" = ").next() == Some(key) {
                found = true;
                format!("{key} = {value}")
            } else {
                l.to_string()
            }
        })
        .collect();
    let mut text = lines.join("\n");
    if !found {
        // Keys the smoke config leaves at their defaults are appended to their section.
        // A section it lacks is appended whole.
        let header = format!("[{section}]\n");
        if text.contains(&header) {
            text = text.replacen(&header, &format!("{header}{key} = {value}\n"), 1);
        } else {
            text = format!("{text}\n{header}{key} = {value}\n");
        }
    }
    text
}

fn refused(args: &[&str], names: &[&str]) {
    let o = robofl().args(args).output().unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{args:?} was accepted");
    assert!(!stderr.contains("panicked"), "{args:?} panicked: {stderr}");
    let first = stderr.lines().find(|l| !l.trim().is_empty()).unwrap_or_default();
    for n in names {
        assert!(first.contains(n), "{args:?}: '{first}' does not name {n}");
    }
}

#[test]
fn every_bad_config_value_is_refused_by_key_and_nothing_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let cases: &[(&str, &str, &str, &str)] = &[
        ("", "rounds", "0", "rounds"),
        ("", "local_steps", "0", "local_steps"),
        ("", "client_batch_size", "0", "client_batch_size"),
        ("", "episodes_per_task", "0", "episodes_per_task"),
        ("", "eval_episodes", "0", "eval_episodes"),
        ("", "eval_execute", "0", "eval_execute"),
        ("", "eval_execute", "99", "eval_execute"),
        ("", "min_participants", "0", "min_participants"),
        ("", "min_participants", "5", "min_participants"),
        ("", "lr", "nan", "lr"),
        ("", "lr", "-1e-3", "lr"),
        ("", "lr", "inf", "lr"),
        ("", "final_lr", "1.0", "final_lr"),
        ("", "warmup_fraction", "1.0", "warmup_fraction"),
        ("", "warmup_fraction", "-0.1", "warmup_fraction"),
        ("", "methods", "[]", "methods"),
        ("", "methods", "[\"fedsgd\"]", "fedsgd"),
        ("", "server_steps", "0", "server_steps"),
        ("base", "pretrain_steps", "0", "pretrain_steps"),
        ("base", "pretrain_lr", "nan", "pretrain_lr"),
        ("base", "pretrain_noise", "-1.0", "pretrain_noise"),
        ("base", "pretrain_batch_size", "0", "pretrain_batch_size"),
        ("lora", "rank", "0", "lora.rank"),
        ("lora", "rank", "5000", "lora.rank"),
        ("lora", "alpha", "nan", "lora.alpha"),
        ("lora", "alpha", "-1.0", "lora.alpha"),
        ("lora", "dropout", "1.0", "lora.dropout"),
        ("lora", "dropout", "-0.5", "lora.dropout"),
        ("routing", "top_k", "0", "routing.top_k"),
        ("routing", "top_k", "9", "routing.top_k"),
        ("routing", "lambda_aux", "nan", "routing.lambda_aux"),
        ("routing", "router_lr_scale", "0.0", "routing.router_lr_scale"),
        ("routing", "router_lr_scale", "nan", "routing.router_lr_scale"),
        ("routing", "router_input", "\"sideways\"", "router_input"),
        ("mosaic", "router_warmup_steps", "-1", "router_warmup_steps"),
        ("mosaic", "router_exploration_steps", "-1", "router_exploration_steps"),
        ("mosaic", "router_exploration_steps", "1", "mosaic.router_exploration_steps"),
        ("mosaic", "router_assignment_steps", "-1", "router_assignment_steps"),
        ("mosaic", "router_assignment_steps", "1", "mosaic.router_assignment_steps"),
        ("mosaic", "router_assignment_weight", "0.0", "mosaic.router_assignment_weight"),
        ("mosaic", "router_assignment_weight", "-inf", "mosaic.router_assignment_weight"),
        ("mosaic", "router_assignment_weight", "1e9", "mosaic.router_assignment_weight"),
        ("mosaic", "router_assignment_weight", "2.0", "mosaic.router_assignment_steps > 0"),
        ("fedmoe", "client_experts", "9", "fedmoe.client_experts"),
        ("", "model", "\"no-such-model\"", "no-such-model"),
        ("", "manifest", "\"no-such-manifest\"", "no-such-manifest"),
    ];
    for (i, (section, key, value, named)) in cases.iter().enumerate() {
        let config = dir.path().join(format!("case{i}.toml"));
        std::fs::write(&config, mutated(section, key, value)).unwrap();
        let out = dir.path().join(format!("run{i}"));
        let config_arg = config.display().to_string();
        let out_arg = out.display().to_string();
        refused(&["simulate", "--config", &config_arg, "--out", &out_arg], &[&config_arg, named]);
        assert!(!out.exists(), "{section}.{key} = {value}: the run directory was written");
    }
    // The dataset section is absent from the smoke config: appended whole.
    for (i, value) in ["0.0", "-1.0", "nan", "2.0"].iter().enumerate() {
        let config = dir.path().join(format!("dataset{i}.toml"));
        let text = tiny_federation(0, &["fedavg"], 1, "")
            + &format!("\n[dataset]\npath = \"/nonexistent\"\ntolerance_s = {value}\n");
        std::fs::write(&config, text).unwrap();
        let out = dir.path().join(format!("dataset-run{i}"));
        let (config_arg, out_arg) = (config.display().to_string(), out.display().to_string());
        refused(
            &["simulate", "--config", &config_arg, "--out", &out_arg],
            &[&config_arg, "dataset.tolerance_s"],
        );
        assert!(!out.exists(), "dataset.tolerance_s = {value}: the run directory was written");
    }
    // Routers that read task evidence need a model that provides it; InternVLA's does not.
    let config = dir.path().join("evidence-on-internvla.toml");
    let text = mutated("routing", "router_input", "\"token-and-task\"").replacen(
        "model = \"tiny\"",
        "model = \"internvla-a1-3b\"",
        1,
    );
    assert!(text.contains("internvla-a1-3b"), "the smoke config names its model");
    std::fs::write(&config, text).unwrap();
    let out = dir.path().join("evidence-run");
    let (config_arg, out_arg) = (config.display().to_string(), out.display().to_string());
    refused(
        &["simulate", "--config", &config_arg, "--out", &out_arg],
        &[&config_arg, "routing.router_input", "internvla-a1-3b"],
    );
    assert!(!out.exists(), "router_input on InternVLA: the run directory was written");
    // The server's share of client-task episodes is a study of the built-in suite: on a
    // dataset it would be the clients' own episodes.
    let config = dir.path().join("study-on-dataset.toml");
    let text = "server_client_task_episodes = 3\n".to_string()
        + &tiny_federation(0, &["fedavg"], 1, "")
        + "\n[dataset]\npath = \"/nonexistent\"\n";
    std::fs::write(&config, text).unwrap();
    let out = dir.path().join("study-run");
    let (config_arg, out_arg) = (config.display().to_string(), out.display().to_string());
    refused(
        &["simulate", "--config", &config_arg, "--out", &out_arg],
        &[&config_arg, "server_client_task_episodes"],
    );
    assert!(!out.exists(), "server_client_task_episodes on a dataset: the run directory was written");
    // Turned robots are a study of the built-in suite: a dataset's actions are its own.
    let config = dir.path().join("frames-on-dataset.toml");
    let text = "action_frames = \"per-family\"\n".to_string()
        + &tiny_federation(0, &["fedavg"], 1, "")
        + "\n[dataset]\npath = \"/nonexistent\"\n";
    std::fs::write(&config, text).unwrap();
    let (config_arg, out_arg) = (config.display().to_string(), out.display().to_string());
    refused(&["simulate", "--config", &config_arg, "--out", &out_arg], &[&config_arg, "action_frames"]);
    assert!(!out.exists(), "action_frames on a dataset: the run directory was written");
    let config = dir.path().join("frames-unknown.toml");
    std::fs::write(
        &config,
        "action_frames = \"sideways\"\n".to_string() + &tiny_federation(0, &["fedavg"], 1, ""),
    )
    .unwrap();
    let config_arg = config.display().to_string();
    refused(&["simulate", "--config", &config_arg, "--out", &out_arg], &[&config_arg, "action_frames"]);
}

#[test]
fn every_bad_flag_is_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out").display().to_string();
    let none = dir.path().join("none").display().to_string();
    let cases: &[(&[&str], &str)] = &[
        (&["simulate", "--rounds", "0"], "--rounds"),
        (&["simulate", "--methods", "fedprox"], "--methods"),
        (&["pretrain", "--out", &out, "--lr", "nan"], "--lr"),
        (&["pretrain", "--out", &out, "--steps", "0"], "--steps"),
        (&["pretrain", "--out", &out, "--batch-size", "0"], "--batch-size"),
        (&["pretrain", "--out", &out, "--noise=-1"], "--noise"),
        (&["pretrain", "--out", &out, "--episodes", "0"], "--episodes"),
        (&["pretrain", "--out", &out, "--episodes", "1000000000000"], "--episodes"),
        (&["pretrain", "--out", &out, "--batch-size", "4097"], "--batch-size"),
        (&["train", "--base", &none, "--out", &out, "--batch-size", "1000000000000"], "--batch-size"),
        (&["eval", "--base", &none, "--episodes", "10001"], "--episodes"),
        (&["comm", "--experts", "1000000000000"], "--experts"),
        (&["probe", &none, "--episodes", "10001"], "--episodes"),
        (&["pretrain", "--out", &out, "--tolerance-s", "0"], "--tolerance-s"),
        (&["train", "--base", &none, "--out", &out, "--tolerance-s", "nan"], "--tolerance-s"),
        (&["train", "--base", &none, "--out", &out, "--alpha", "nan"], "--alpha"),
        (&["train", "--base", &none, "--out", &out, "--rank", "0"], "--rank"),
        (&["train", "--base", &none, "--out", &out, "--dropout", "1"], "--dropout"),
        (&["eval", "--base", &none, "--episodes", "0"], "--episodes"),
        (&["eval", "--base", &none, "--execute", "0"], "--execute"),
        (&["eval", "--base", &none, "--action-frames", "sideways"], "--action-frames"),
        (&["comm", "--rank", "0"], "--rank"),
        (&["comm", "--rank", "5000"], "--rank"),
        (&["comm", "--experts", "0"], "--experts"),
        (&["comm", "--client-experts", "9"], "--client-experts"),
        (&["comm", "--method", "fedprox"], "--method"),
        (&["convert", "--moe", &none, "--out", &out, "--rank", "0"], "--rank"),
        (&["server", "--method", "centralized", "--insecure"], "--method"),
        (&["server", "--method", "robofl", "--insecure", "--deadline", "0"], "--deadline"),
        (&["server", "--method", "robofl", "--insecure", "--min-participants", "0"], "--min-participants"),
        (&["server", "--method", "robofl", "--insecure", "--min-participants", "9"], "--min-participants"),
        (&["serve", "--base", &none, "--max-batch", "0"], "--max-batch"),
        (&["serve", "--base", &none, "--inference-threads", "0"], "--inference-threads"),
        (&["serve", "--base", &none, "--batch-window-ms", "1001"], "--batch-window-ms"),
        (&["serve", "--base", &none, "--max-frame-mib", "17592186044416"], "--max-frame-mib"),
        (&["probe", &none, "--episodes", "0"], "--episodes"),
        (&["probe", &none, "--stride", "0"], "--stride"),
        (&["probe", &none], &none),
    ];
    for (args, flag) in cases {
        refused(args, &[flag]);
    }
    assert!(!Path::new(&out).exists(), "a refused command wrote its output");
}

/// Every file under `dir`, relative, sorted.
fn files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push(p.strip_prefix(dir).unwrap().to_path_buf());
            }
        }
    }
    out.sort();
    out
}

/// Same config and seed, same bytes: every checkpoint, adapter and state file of two
/// runs (wall times aside, which only the JSON reports carry).
#[test]
fn two_identical_runs_write_identical_files() {
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("sim.toml");
    std::fs::write(&config, tiny_federation(1, &["fedavg", "fedmoe", "mosaic-fard-pcea"], 2, "")).unwrap();
    let runs: Vec<PathBuf> = ["a", "b"].iter().map(|n| dir.path().join(n)).collect();
    for out in &runs {
        let o = robofl().arg("simulate").arg("--config").arg(&config).arg("--out").arg(out).output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let (a, b) = (files(&runs[0]), files(&runs[1]));
    assert_eq!(a, b, "the runs wrote different files");
    let binary: Vec<&PathBuf> =
        a.iter().filter(|f| f.extension().is_some_and(|e| e == "safetensors")).collect();
    assert!(binary.len() > 10, "{binary:?}");
    for f in binary {
        let (x, y) = (std::fs::read(runs[0].join(f)).unwrap(), std::fs::read(runs[1].join(f)).unwrap());
        assert!(x == y, "{} differs between two identical runs", f.display());
    }
}

/// An adapter file whose metadata asks for an adapter that cannot be built (top-k 0 of
/// its experts, rank 0, NaN α) is refused naming the file and the field; a tensor of the
/// wrong shape is refused naming the file and the tensor.
#[test]
fn a_damaged_adapter_file_is_refused_by_file_and_field() {
    use robofl_adapters::{tensor_store, HostTensor};
    let dir = tempfile::tempdir().unwrap();
    let base = dir.path().join("base");
    common::pretrain_tiny_base(&base);
    let trained = dir.path().join("lora");
    let o = robofl()
        .args(["train", "--steps", "1", "--batch-size", "2", "--episodes", "1", "--rank", "2", "--base"])
        .arg(&base)
        .arg("--out")
        .arg(&trained)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (tensors, meta) = tensor_store::load(&trained.join("adapter.safetensors")).unwrap();
    let kinds = [
        (r#"{"kind":"experts","rank":2,"alpha":4.0,"dropout":0.0,"experts":2,"top_k":0}"#, "top_k"),
        (r#"{"kind":"lora","rank":0,"alpha":4.0,"dropout":0.0}"#, "rank"),
        (r#"{"kind":"lora","rank":2,"alpha":-4.0,"dropout":0.0}"#, "alpha"),
    ];
    for (i, (kind, field)) in kinds.iter().enumerate() {
        let mut meta = meta.clone();
        meta.insert("adapter".into(), kind.to_string());
        let file = dir.path().join(format!("bad{i}.safetensors"));
        tensor_store::save(&file, &tensors, &meta).unwrap();
        let file_arg = file.display().to_string();
        let base_arg = base.display().to_string();
        refused(
            &["eval", "--base", &base_arg, "--adapter", &file_arg, "--episodes", "1"],
            &[&file_arg, field],
        );
    }
    let mut reshaped = tensors.clone();
    let (key, t) =
        reshaped.iter_mut().find(|(k, _)| k.ends_with("lora.lora_a")).map(|(k, t)| (k.clone(), t)).unwrap();
    *t = HostTensor::new(vec![t.data.len()], t.data.clone());
    let file = dir.path().join("reshaped.safetensors");
    tensor_store::save(&file, &reshaped, &meta).unwrap();
    let (file_arg, base_arg) = (file.display().to_string(), base.display().to_string());
    refused(&["eval", "--base", &base_arg, "--adapter", &file_arg, "--episodes", "1"], &[&file_arg, &key]);
}

/// A model config (TOML) with a size that would build an empty tensor or divide by zero,
/// or a non-positive norm ε, is refused naming the file and the field.
#[test]
fn every_bad_model_size_is_refused_by_file_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let tiny = include_str!("../../../configs/models/tiny.toml");
    let cases = [
        "num_layers",
        "num_heads",
        "head_dim",
        "num_kv_heads",
        "image_size",
        "patch_size",
        "latent_grid",
        "latent_dim",
        "state_dim",
        "action_dim",
        "chunk_size",
        "history_stride",
        "max_instruction_tokens",
        "inference_steps",
        "hidden",
        "mlp",
        "rms_eps",
    ];
    for key in cases {
        let mut done = false;
        let text: Vec<String> = tiny
            .lines()
            .map(|l| {
                if !done && l.split(" = ").next() == Some(key) {
                    done = true;
                    format!("{key} = 0")
                } else {
                    l.to_string()
                }
            })
            .collect();
        assert!(done, "tiny.toml has no '{key}'");
        let file = dir.path().join(format!("{key}.toml"));
        std::fs::write(&file, text.join("\n")).unwrap();
        let out = dir.path().join(format!("out-{key}"));
        let (file_arg, out_arg) = (file.display().to_string(), out.display().to_string());
        refused(&["pretrain", "--model", &file_arg, "--out", &out_arg, "--steps", "1"], &[&file_arg, key]);
        assert!(!out.exists(), "{key} = 0: a checkpoint was written");
    }
}

/// A manifest that names a task the benchmark does not have is refused naming the
/// manifest file and the task, before the run directory exists.
#[test]
fn a_manifest_with_an_unknown_task_is_refused_by_file_and_task() {
    let dir = tempfile::tempdir().unwrap();
    let manifest = dir.path().join("silos.toml");
    let text =
        include_str!("../../../configs/manifests/builtin.toml").replace("\"reach_red\"", "\"reach_purple\"");
    std::fs::write(&manifest, text).unwrap();
    let out = dir.path().join("run");
    let (m, o) = (manifest.display().to_string(), out.display().to_string());
    refused(&["simulate", "--manifest", &m, "--out", &o], &[&m, "reach_purple"]);
    assert!(!out.exists(), "the run directory was written");
}
