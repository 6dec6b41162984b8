//! The Zenoh session a `[[bridge]]` describes: peer or client, its
//! endpoints, TLS; no multicast scouting (the peer is named, and a lab's
//! other sessions stay out of it).

use std::path::Path;

use foresight_runtime::setup::{BridgeMode, BridgeSpec, Setup};

#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    #[error("bridge `{bridge}`: setting `{key}` = {value}: {detail}")]
    Config { bridge: String, key: &'static str, value: String, detail: String },
    #[error("bridge `{bridge}`: cannot open the Zenoh session ({endpoints}): {detail}")]
    Open { bridge: String, endpoints: String, detail: String },
}

fn json_list(items: &[String]) -> String {
    let quoted: Vec<String> = items.iter().map(|s| json_string(s)).collect();
    format!("[{}]", quoted.join(", "))
}

fn json_string(s: &str) -> String {
    format!("\"{}\"", s.replace('\\', "\\\\").replace('"', "\\\""))
}

fn path_string(setup: &Setup, p: &Path) -> String {
    json_string(&setup.relative(p).display().to_string())
}

/// The Zenoh configuration of `spec`.
pub fn config(setup: &Setup, spec: &BridgeSpec) -> Result<zenoh::Config, SessionError> {
    let bridge = spec.name.get_ref().clone();
    let mut settings: Vec<(&'static str, String)> = vec![
        ("mode", json_string(if spec.mode == BridgeMode::Client { "client" } else { "peer" })),
        ("scouting/multicast/enabled", "false".into()),
        // Open returns at once: the peer is named, there is nothing to scout.
        ("open/return_conditions/connect_scouted", "false".into()),
        ("listen/endpoints", json_list(&spec.listen)),
        ("connect/endpoints", json_list(&spec.connect)),
    ];
    if spec.mode == BridgeMode::Peer {
        // A peer keeps dialling a host that is not up yet, or went away.
        settings.push(("connect/timeout_ms", "-1".into()));
        settings.push(("connect/exit_on_failure", "false".into()));
        settings.push(("listen/exit_on_failure", "true".into()));
    }
    if let Some(tls) = &spec.tls {
        settings.push(("transport/link/tls/root_ca_certificate", path_string(setup, &tls.root_ca)));
        if let (Some(cert), Some(key)) = (&tls.cert, &tls.key) {
            let (cert, key) = (path_string(setup, cert), path_string(setup, key));
            settings.push(("transport/link/tls/listen_certificate", cert.clone()));
            settings.push(("transport/link/tls/listen_private_key", key.clone()));
            settings.push(("transport/link/tls/connect_certificate", cert));
            settings.push(("transport/link/tls/connect_private_key", key));
            settings.push(("transport/link/tls/enable_mtls", "true".into()));
        }
    }
    let mut config = zenoh::Config::default();
    for (key, value) in settings {
        config.insert_json5(key, &value).map_err(|e| SessionError::Config {
            bridge: bridge.clone(),
            key,
            value: value.clone(),
            detail: e.to_string(),
        })?;
    }
    Ok(config)
}

/// Opens the session (a client fails here when no peer answers).
pub fn open(setup: &Setup, spec: &BridgeSpec) -> Result<zenoh::Session, SessionError> {
    use zenoh::Wait;
    let config = config(setup, spec)?;
    let endpoints = [&spec.listen[..], &spec.connect[..]].concat().join(", ");
    zenoh::open(config).wait().map_err(|e| SessionError::Open {
        bridge: spec.name.get_ref().clone(),
        endpoints,
        detail: e.to_string(),
    })
}
