//! The service over Zenoh with TLS and mutual authentication (feature `zenoh-tls`; loopback
//! only, a unique port per case, the test-only certificates of tests/fixtures/tls): a robot
//! holding a certificate of the service's CA learns and queries bit for bit as in process;
//! a client that trusts another CA, one without a client certificate, one with a certificate
//! of another CA, and a plain-TCP client get no service (`ServiceNotFound`), and none of
//! their samples reaches the model.
#![cfg(feature = "zenoh-tls")]
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic, missing_docs)]

mod common;

use std::path::{Path, PathBuf};
use std::time::Duration;

use lsogp::{Estimate, Learner};
use lsogp_client::{ClientError, Endpoints, ZenohClient};

fn fixture(name: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/tls")
        .join(name)
        .display()
        .to_string()
}

/// A Zenoh configuration file: a peer, scouting off, TLS with these settings.
fn config(dir: &Path, file: &str, endpoints: &str, tls: &str) -> PathBuf {
    let path = dir.join(file);
    let text = format!(
        r#"{{
  mode: "peer",
  {endpoints},
  scouting: {{ multicast: {{ enabled: false }}, gossip: {{ enabled: false }} }},
  transport: {{ link: {{ tls: {{ {tls} }} }} }},
}}"#
    );
    std::fs::write(&path, text).unwrap();
    path
}

/// A robot's TLS settings: trust `ca`, present `cert` (mTLS: `enable_mtls` on the connecting
/// side too, or Zenoh sends no certificate) if given.
fn robot_tls(ca: &str, cert: Option<&str>) -> String {
    let mut s = format!("root_ca_certificate: {:?}", fixture(ca));
    if let Some(c) = cert {
        s += &format!(
            ", enable_mtls: true, connect_certificate: {:?}, connect_private_key: {:?}",
            fixture(&format!("{c}.pem")),
            fixture(&format!("{c}-key.pem"))
        );
    }
    s
}

fn connect_with(name: &str, cfg: PathBuf, timeout: Duration) -> Result<ZenohClient, ClientError> {
    ZenohClient::connect(
        name,
        &Endpoints {
            config: Some(cfg),
            ..Endpoints::default()
        },
        timeout,
    )
}

/// Open a session with the config file `cfg` (if it opens) and put one sample on `name`'s
/// samples key every 50 ms for `d` as stream `stream_id`, blocking on congestion (none
/// dropped on the way).
fn put_for(name: &str, cfg: PathBuf, stream_id: u64, d: Duration) {
    use lsogp_client::zenoh::lib::Wait;
    let e = Endpoints {
        config: Some(cfg),
        ..Endpoints::default()
    };
    let Ok(session) = e.open(false) else {
        return;
    };
    let (x, y) = common::samples(1, 9)[0];
    let mut sample = lsogp_client::wire::Sample {
        version: lsogp_client::wire::PROTOCOL_VERSION,
        dx: 7,
        dy: 3,
        stream_id,
        ..Default::default()
    };
    sample.x[..7].copy_from_slice(&x);
    sample.y[..3].copy_from_slice(&y);
    let key = lsogp_client::zenoh::samples_key(name);
    let end = std::time::Instant::now() + d;
    while std::time::Instant::now() < end {
        sample.seq += 1;
        session
            .put(&key, lsogp_client::zenoh::encode(&sample))
            .congestion_control(lsogp_client::zenoh::lib::qos::CongestionControl::Block)
            .wait()
            .unwrap();
        std::thread::sleep(Duration::from_millis(50));
    }
    // The last puts on their way before the session closes.
    std::thread::sleep(Duration::from_millis(300));
}

#[test]
fn zenoh_tls_with_mutual_authentication_admits_only_the_robots_of_its_ca() {
    let _w = common::watchdog(240);
    let dir = std::env::temp_dir().join(lsogp_testkit::process::unique("ztls"));
    std::fs::create_dir_all(&dir).unwrap();
    let port = common::free_port();
    let at = format!("tls/127.0.0.1:{port}");
    let service_cfg = config(
        &dir,
        "service.json5",
        &format!("listen: {{ endpoints: [{at:?}] }}"),
        &format!(
            "root_ca_certificate: {:?}, listen_certificate: {:?}, listen_private_key: {:?}, enable_mtls: true",
            fixture("ca.pem"),
            fixture("server.pem"),
            fixture("server-key.pem")
        ),
    );
    let svc = common::Service::start_with(
        &lsogp_testkit::process::unique("ztls"),
        &["--zenoh-config", service_cfg.to_str().unwrap()],
    );
    let connect = format!("connect: {{ endpoints: [{at:?}] }}, listen: {{ endpoints: [] }}");
    let robot_cfg = config(
        &dir,
        "robot.json5",
        &connect,
        &robot_tls("ca.pem", Some("robot")),
    );
    let mut robot = connect_with(&svc.name, robot_cfg.clone(), Duration::from_secs(8))
        .unwrap_or_else(|e| panic!("the robot with the CA's certificate: {e}"));
    let mut reference = lsogp::LocalLearner::new(lsogp::Params::arm().check().unwrap());
    let mut seq = 0;
    for (x, y) in common::samples(150, 5) {
        seq = robot.learn(&x, &y).unwrap();
        reference.learn(&x, &y).unwrap();
    }
    let (mut got, mut want) = (Estimate::new(7, 3), Estimate::new(7, 3));
    for (i, (x, _)) in common::samples(10, 6).into_iter().enumerate() {
        robot
            .jacobian(&x, (i == 0).then_some(seq), &mut got)
            .unwrap();
        reference.jacobian(&x, None, &mut want).unwrap();
        assert_eq!((&got.mean, &got.jacobian), (&want.mean, &want.jacobian));
    }
    // The control for the puts below: on a session with the robot's settings they arrive.
    let before = robot.stats().unwrap().received;
    put_for(&svc.name, robot_cfg.clone(), 1000, Duration::from_secs(2));
    let arrived = robot.stats().unwrap().received - before;
    assert!(arrived > 0, "no put arrived over the accepted settings");
    // Refused: another CA trusted (the service's certificate does not verify), no client
    // certificate, a client certificate of another CA, and plain TCP on the TLS port.
    let refused = [
        (
            "other-ca",
            robot_tls("other-ca.pem", Some("robot")),
            connect.clone(),
        ),
        ("no-cert", robot_tls("ca.pem", None), connect.clone()),
        (
            "intruder",
            robot_tls("ca.pem", Some("intruder")),
            connect.clone(),
        ),
        (
            "tcp",
            robot_tls("ca.pem", Some("robot")),
            format!(
                "connect: {{ endpoints: [\"tcp/127.0.0.1:{port}\"] }}, listen: {{ endpoints: [] }}"
            ),
        ),
    ];
    for (i, (tag, tls, endpoints)) in refused.into_iter().enumerate() {
        let cfg = config(&dir, &format!("{tag}.json5"), &endpoints, &tls);
        // As long as the accepted robot was given, so a slow handshake is not taken for a
        // refusal.
        match connect_with(&svc.name, cfg.clone(), Duration::from_secs(8)) {
            Err(ClientError::ServiceNotFound { .. }) => {}
            Err(e) => panic!("{tag}: expected ServiceNotFound, got {e}"),
            Ok(_) => panic!("{tag}: reached the service"),
        }
        // Samples put on a session with these settings (if it opens at all) go nowhere.
        put_for(&svc.name, cfg, 1001 + i as u64, Duration::from_secs(2));
    }
    let s = robot.stats().unwrap();
    assert_eq!(
        s.received,
        150 + arrived,
        "a refused session's puts reached the model"
    );
    assert_eq!(s.learned, 150 + arrived);
    std::fs::remove_dir_all(&dir).unwrap();
}
