use super::*;

#[test]
fn defaults_are_valid() {
    assert!(Config::default().validate().is_ok());
}

#[test]
fn bad_values_name_the_key() {
    let mut c = Config::default();
    c.scheduler.max_batch_size = 0;
    assert!(c.validate().unwrap_err().starts_with("scheduler.max_batch_size"));
    for bad in [0.0, 0.05, f64::NAN, 1e9] {
        let mut c = Config::default();
        c.scheduler.call_timeout_s = bad;
        assert!(c.validate().unwrap_err().starts_with("scheduler.call_timeout_s: expected seconds"), "{bad}");
    }
    let mut c = Config::default();
    c.addr = "nowhere".into();
    assert!(c.validate().unwrap_err().starts_with("addr"));
    let mut c = Config::default();
    c.scheduler.max_queue_rows = 15;
    assert!(c.validate().unwrap_err().starts_with("scheduler.max_queue_rows: 15 is below limits.max_num_samples 16"));
    for bad in [0.0, -1.0, f64::NAN, 1e300] {
        let mut c = Config::default();
        c.limits.stream_idle_timeout_s = bad;
        assert!(c.validate().unwrap_err().starts_with("limits.stream_idle_timeout_s"), "{bad}");
    }
    let mut c = Config::default();
    c.limits.max_stream_sessions_per_connection = 0;
    assert!(c.validate().unwrap_err().starts_with("limits.max_stream_sessions_per_connection"));
    let mut c = Config::default();
    c.transport.http2_keepalive_timeout_s = 1e300;
    assert!(c.validate().unwrap_err().starts_with("transport.http2_keepalive_timeout_s"));
}

#[test]
fn unknown_keys_are_refused() {
    let dir = std::env::temp_dir().join(format!("dap-cfg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("c.toml");
    std::fs::write(&p, "[scheduler]\nmax_batch = 3\n").unwrap();
    let e = Config::load(Some(&p)).unwrap_err();
    assert!(e.contains("c.toml") && e.contains("scheduler.max_batch"), "{e}");
    std::fs::write(&p, "[scheduler]\nmax_batch_size = \"many\"\n").unwrap();
    let e = Config::load(Some(&p)).unwrap_err();
    assert!(e.contains("scheduler.max_batch_size: expected integer"), "{e}");
    std::fs::write(
        &p,
        "[scheduler]\nmax_batch_size = -3\nbatching = \"wave\"\n[post_tune]\nmax_lat_accel_mps2 = 2.5\n",
    )
    .unwrap();
    let e = Config::load(Some(&p)).unwrap_err();
    assert!(e.contains("scheduler.max_batch_size: ") && e.contains("-3"), "{e}");
    std::fs::write(&p, "[scheduler]\nbatching = \"wave\"\n[post_tune]\nmax_lat_accel_mps2 = 2.5\n").unwrap();
    let c = Config::load(Some(&p)).unwrap();
    assert_eq!((c.scheduler.batching, c.post_tune.max_lat_accel_mps2), (BatchingMode::Wave, 2.5));
    let _ = std::fs::remove_dir_all(&dir);
}

fn env(vars: &[(&str, &str)]) -> Result<Config, String> {
    Config::default().apply_env_vars(vars.iter().map(|(k, v)| (k.to_string(), v.to_string())))
}

#[test]
fn every_key_has_an_env_override() {
    assert_eq!(env_name("scheduler.max_batch_size"), "DAP_SCHEDULER__MAX_BATCH_SIZE");
    let c = env(&[
        ("DAP_ADDR", "0.0.0.0:1"),
        ("DAP_SCHEDULER__MAX_BATCH_SIZE", "8"),
        ("DAP_SCHEDULER__BATCHING", "wave"),
        ("DAP_SCHEDULER__SPINNING", "true"),
        ("DAP_POST_TUNE__MAX_LAT_ACCEL_MPS2", "3"),
        ("DAP_TLS__CERT", "/etc/tls/tls.crt"),
        ("DAP_CONFIG", "ignored.toml"),
        ("DAP_VENV", "/not/a/key"),
    ])
    .unwrap();
    assert_eq!(c.addr, "0.0.0.0:1");
    assert_eq!(c.scheduler.max_batch_size, 8);
    assert_eq!(c.scheduler.batching, BatchingMode::Wave);
    assert!(c.scheduler.spinning);
    assert_eq!(c.post_tune.max_lat_accel_mps2, 3.0);
    assert_eq!(c.tls.cert, Path::new("/etc/tls/tls.crt"));
    // Every key's variable is accepted with its own default value.
    let vars: Vec<(String, String)> = keys()
        .into_iter()
        .map(|(k, v)| (env_name(&k), v.as_str().map(String::from).unwrap_or_else(|| v.to_string())))
        .collect();
    assert!(Config::default().apply_env_vars(vars).is_ok());
}

#[test]
fn bad_env_values_name_the_key() {
    let e = env(&[("DAP_SCHEDULER__MAX_BATCH_SIZE", "lots")]).unwrap_err();
    assert!(e.starts_with("scheduler.max_batch_size (from DAP_SCHEDULER__MAX_BATCH_SIZE)"), "{e}");
    let e = env(&[("DAP_SCHEDULER__BATCHING", "sometimes")]).unwrap_err();
    assert!(e.starts_with("scheduler.batching"), "{e}");
    let e = env(&[("DAP_SCHEDULER__LANES", "-1")]).unwrap_err();
    assert!(e.starts_with("scheduler.lanes"), "{e}");
    let e = env(&[("DAP_SCHEDULER__MAX_BATCH", "3")]).unwrap_err();
    assert!(e.contains("DAP_SCHEDULER__MAX_BATCH") && e.contains("scheduler.max_batch"), "{e}");
}

#[test]
fn deployment_doc_lists_every_key_and_variable() {
    let doc = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/DEPLOYMENT.md")).unwrap();
    for (k, _) in keys() {
        let row = format!("| `{k}` | `{}` |", env_name(&k));
        assert!(doc.contains(&row), "docs/DEPLOYMENT.md lacks the row {row}");
    }
}
