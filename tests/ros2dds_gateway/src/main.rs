//! `grapple-ros2dds-gateway -c CONFIG`: a Zenoh session from CONFIG (a JSON5 Zenoh config with a
//! `plugins.ros2dds` section) running the ROS 2 / DDS plugin, until SIGTERM or SIGINT.
//! Timestamping is turned on: the plugin's caches for transient-local readers need it.

use zenoh::{
    config::Config,
    internal::{plugins::PluginsManager, runtime::RuntimeBuilder},
};

fn config_path() -> Result<String, String> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match args.as_slice() {
        [flag, path] if flag == "-c" || flag == "--config" => Ok(path.clone()),
        _ => Err("usage: grapple-ros2dds-gateway -c CONFIG".into()),
    }
}

async fn run() -> Result<(), String> {
    let path = config_path()?;
    let mut config = Config::from_file(&path).map_err(|e| format!("{path}: {e}"))?;
    config
        .insert_json5("timestamping/enabled", "true")
        .map_err(|e| e.to_string())?;
    config
        .insert_json5("plugins_loading/enabled", "true")
        .map_err(|e| e.to_string())?;
    let mut plugins = PluginsManager::static_plugins_only();
    plugins.declare_static_plugin::<zenoh_plugin_ros2dds::ROS2Plugin, &str>("ros2dds", true);
    let mut runtime = RuntimeBuilder::new(config)
        .plugins_manager(plugins)
        .build()
        .await
        .map_err(|e| e.to_string())?;
    runtime.start().await.map_err(|e| e.to_string())?;
    let mut terminate = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
        .map_err(|e| e.to_string())?;
    tokio::select! {
        _ = terminate.recv() => {},
        _ = tokio::signal::ctrl_c() => {},
    }
    runtime.close().await.map_err(|e| e.to_string())
}

#[tokio::main]
async fn main() {
    zenoh::init_log_from_env_or("error");
    if let Err(problem) = run().await {
        eprintln!("grapple-ros2dds-gateway: {problem}");
        std::process::exit(2);
    }
}
