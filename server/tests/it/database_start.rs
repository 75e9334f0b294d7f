//! The server binary's start on PostgreSQL: a database that comes up late is waited for (each
//! try logged), one that never does is given up on with one clean error, and no log line nor
//! error ever shows the password, wherever the URL carries it (`user:password@`, the query
//! string's `password=`).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
#![cfg(unix)]

use crate::sigkill;
use crate::support::{self, free_port};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// The password every URL of these tests carries; no output may contain it.
const SECRET: &str = "hunter2-never-logged";

const RETRY: &str = "database not reachable yet; trying again";

/// The binary with JSON logs, gRPC on `grpc`, `env` added, its stdout and stderr in `dir`.
fn command(dir: &Path, grpc: u16, env: &[(&str, &str)]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_lavira-server"));
    c.args(["--log-format", "json", "--data-dir"])
        .arg(dir.join("data"))
        .args([
            "--grpc-addr",
            &format!("127.0.0.1:{grpc}"),
            "--http-addr",
            "127.0.0.1:0",
            "--admin-addr",
            "127.0.0.1:0",
        ])
        .env_remove("LAVIRA_DATABASE_URL")
        .env_remove("LAVIRA_CONFIG")
        .envs(env.iter().copied())
        .stdout(Stdio::from(
            std::fs::File::create(dir.join("stdout")).unwrap(),
        ))
        .stderr(Stdio::from(
            std::fs::File::create(dir.join("stderr")).unwrap(),
        ));
    c
}

/// What the process wrote: its log lines (stdout, one JSON object each) and stderr.
fn output(dir: &Path) -> (Vec<serde_json::Value>, String) {
    let stdout = std::fs::read_to_string(dir.join("stdout")).unwrap();
    let stderr = std::fs::read_to_string(dir.join("stderr")).unwrap();
    for text in [&stdout, &stderr] {
        assert!(!text.contains(SECRET), "the password was written:\n{text}");
    }
    let lines = stdout
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect();
    (lines, stderr)
}

fn message(line: &serde_json::Value) -> &str {
    line["fields"]["message"].as_str().unwrap_or_default()
}

/// Runs `c` to its exit (at most 30 s) and returns its exit code.
fn run(mut c: Command) -> Option<i32> {
    let mut child = c.spawn().unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status.code();
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("the server did not exit");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn a_database_that_never_answers_is_retried_then_given_up_on_without_its_password() {
    // Nothing listens on the port: every try is refused at once.
    let port = free_port();
    let dir = tempfile::tempdir().unwrap();
    let url = format!("postgres://lavira@127.0.0.1:{port}/lavira?password={SECRET}");
    let code = run(command(
        dir.path(),
        free_port(),
        &[
            ("LAVIRA_DATABASE_URL", &url),
            ("LAVIRA_DATABASE_CONNECT_WAIT_S", "2"),
        ],
    ));
    assert_eq!(code, Some(1));
    let (lines, stderr) = output(dir.path());
    // Pauses of 0.25, 0.5 and 1 s fit in 2 s, the next (2 s) does not: four tries.
    let retries: Vec<_> = lines.iter().filter(|l| message(l) == RETRY).collect();
    let attempts: Vec<u64> = retries
        .iter()
        .map(|l| l["fields"]["attempt"].as_u64().unwrap())
        .collect();
    assert_eq!(attempts, [1, 2, 3], "{lines:#?}");
    let pauses: Vec<f64> = retries
        .iter()
        .map(|l| l["fields"]["retry_in_s"].as_f64().unwrap())
        .collect();
    assert_eq!(pauses, [0.25, 0.5, 1.0]);
    for l in &retries {
        let e = l["fields"]["error"].as_str().unwrap();
        assert_eq!(e.matches("error connecting to server").count(), 1, "{e}");
    }
    // One line, each cause once, the URL masked.
    let stderr = stderr.trim();
    assert_eq!(stderr.lines().count(), 1, "{stderr}");
    assert!(
        stderr.starts_with(&format!(
            "lavira-server: database postgres://lavira@127.0.0.1:{port}/lavira?password=***: \
             not reachable after 4 attempts in "
        )),
        "{stderr}"
    );
    assert_eq!(
        stderr.matches("error connecting to server").count(),
        1,
        "{stderr}"
    );
    assert!(stderr.contains("Connection refused"), "{stderr}");
}

/// The other forms a password takes, each refused at once (no retry budget): never shown.
#[test]
fn no_form_of_the_password_reaches_the_output() {
    let port = free_port();
    for url in [
        format!("postgres://lavira:{SECRET}@127.0.0.1:{port}/lavira"),
        format!("postgresql://127.0.0.1:{port}/lavira?sslmode=disable&password={SECRET}"),
        // Not a URL: refused by the settings, the password masked in the refusal.
        format!("host=127.0.0.1 port={port} password={SECRET} dbname=lavira"),
    ] {
        let dir = tempfile::tempdir().unwrap();
        let code = run(command(
            dir.path(),
            free_port(),
            &[
                ("LAVIRA_DATABASE_URL", &url),
                ("LAVIRA_DATABASE_CONNECT_WAIT_S", "0"),
            ],
        ));
        assert_eq!(code, Some(1), "{url}");
        let (lines, stderr) = output(dir.path());
        assert!(
            lines.iter().all(|l| message(l) != RETRY),
            "{url}: {lines:?}"
        );
        assert!(stderr.contains("***"), "{url}: {stderr}");
    }
}

/// PostgreSQL reachable only some 2 s after the server started (a proxy to the test
/// database that starts listening late): the server waits, logging each try, then serves;
/// its start-up lines show the URL without the password.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_database_that_comes_up_late_is_waited_for() {
    let Some(url) = support::fresh_database("late_database") else {
        return;
    };
    let (scheme_user, rest) = url.rsplit_once('@').unwrap();
    let (real, db) = rest.split_once('/').unwrap();
    let real = real.to_string();
    let late = free_port();
    // The password is accepted by the driver and, on the test server's trust
    // authentication, never asked for.
    let late_url = format!("{scheme_user}@127.0.0.1:{late}/{db}?password={SECRET}");
    let dir = tempfile::tempdir().unwrap();
    let grpc = free_port();
    let mut c = command(
        dir.path(),
        grpc,
        &[
            ("LAVIRA_DATABASE_URL", &late_url),
            ("LAVIRA_DATABASE_CONNECT_WAIT_S", "30"),
        ],
    );
    let server = sigkill::Server(c.spawn().unwrap());

    tokio::time::sleep(Duration::from_secs(2)).await;
    let listener = tokio::net::TcpListener::bind(("127.0.0.1", late))
        .await
        .unwrap();
    tokio::spawn(async move {
        while let Ok((mut inbound, _)) = listener.accept().await {
            let real = real.clone();
            tokio::spawn(async move {
                if let Ok(mut outbound) = tokio::net::TcpStream::connect(&real).await {
                    let _ = tokio::io::copy_bidirectional(&mut inbound, &mut outbound).await;
                }
            });
        }
    });
    let mut client = sigkill::connect(grpc).await;
    let ep = sigkill::create_episode(&mut client).await;
    assert!(!ep.id.is_empty());
    drop(server);

    let (lines, _) = output(dir.path());
    let retries = lines.iter().filter(|l| message(l) == RETRY).count();
    assert!(retries >= 2, "{lines:#?}");
    let started = lines
        .iter()
        .find(|l| message(l) == "episodes in PostgreSQL")
        .unwrap_or_else(|| panic!("{lines:#?}"));
    assert_eq!(
        started["fields"]["database"].as_str().unwrap(),
        format!("{scheme_user}@127.0.0.1:{late}/{db}?password=***")
    );
    eprintln!(
        "the server tried {} times before the database came up",
        retries + 1
    );
}
