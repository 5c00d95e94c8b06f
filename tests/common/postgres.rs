//! PostgreSQL for the rig-store tests: a fresh database per test on the server
//! `scripts/setup-postgres.sh` starts (its URL in `UPOSE3D_TEST_POSTGRES_URL`;
//! `scripts/test.sh` sets it and `UPOSE3D_REQUIRE_SERVICES=1`), and a TCP proxy
//! in front of it that a test can cut and restore: the database "goes down" for
//! the store exactly as a network or server outage looks to a client.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use tokio::net::{TcpListener, TcpSocket, TcpStream};
use tokio::task::JoinHandle;

/// The admin URL, or `None` (with a note) where no server was set up and none is
/// required; a run that requires one and lacks it fails.
pub fn admin_url() -> Option<String> {
    match std::env::var("UPOSE3D_TEST_POSTGRES_URL") {
        Ok(url) if !url.is_empty() => Some(url),
        _ if services_required() => {
            panic!("UPOSE3D_REQUIRE_SERVICES=1 but UPOSE3D_TEST_POSTGRES_URL is unset")
        }
        _ => {
            eprintln!(
                "skipped: no PostgreSQL (run scripts/test.sh, or set UPOSE3D_TEST_POSTGRES_URL)"
            );
            None
        }
    }
}

/// Whether the run must have the real services (PostgreSQL, HAProxy) rather
/// than skip the tests that need them (`scripts/test.sh` requires them).
pub fn services_required() -> bool {
    std::env::var("UPOSE3D_REQUIRE_SERVICES").as_deref() == Ok("1")
}

/// A database of its own for one test, dropped with it.
pub struct TestDatabase {
    admin: String,
    pub name: String,
    pub url: String,
}

static NEXT: AtomicU64 = AtomicU64::new(0);

impl TestDatabase {
    pub async fn create(admin: &str) -> Self {
        let name = format!(
            "upose3d_test_{}_{}",
            std::process::id(),
            NEXT.fetch_add(1, Ordering::SeqCst)
        );
        execute(admin, &format!("CREATE DATABASE {name}")).await;
        let url = with_database(admin, &name);
        Self {
            admin: admin.to_string(),
            name,
            url,
        }
    }

    /// The URL through `proxy` instead of straight to the server.
    pub fn url_through(&self, proxy: &Proxy) -> String {
        let (scheme, rest) = self.url.split_once("://").expect("a URL");
        let (user_info, after) = rest.split_once('@').expect("a user in the URL");
        let (_, path) = after.split_once('/').expect("a database in the URL");
        format!("{scheme}://{user_info}@{}/{path}", proxy.address)
    }
}

impl Drop for TestDatabase {
    fn drop(&mut self) {
        let admin = self.admin.clone();
        let name = self.name.clone();
        // Drop runs outside any runtime; a small one of its own does the work.
        let _ = std::thread::spawn(move || {
            let runtime = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .expect("runtime");
            runtime.block_on(execute(
                &admin,
                &format!("DROP DATABASE IF EXISTS {name} WITH (FORCE)"),
            ));
        })
        .join();
    }
}

/// `url` with its database replaced by `database`.
fn with_database(url: &str, database: &str) -> String {
    let (base, _) = url.rsplit_once('/').expect("a database in the URL");
    format!("{base}/{database}")
}

/// Runs one statement as the admin.
pub async fn execute(url: &str, sql: &str) {
    let (client, connection) = tokio_postgres::connect(url, tokio_postgres::NoTls)
        .await
        .unwrap_or_else(|e| panic!("connect to the test PostgreSQL at {url}: {e}"));
    let task = tokio::spawn(connection);
    client
        .batch_execute(sql)
        .await
        .unwrap_or_else(|e| panic!("{sql}: {e}"));
    drop(client);
    let _ = task.await;
}

/// A TCP forwarder to the PostgreSQL server that can be cut (every open
/// connection closed, new ones refused) and restored on the same port.
pub struct Proxy {
    pub address: String,
    upstream: String,
    accept: Mutex<Option<JoinHandle<()>>>,
    links: Arc<Mutex<Vec<JoinHandle<()>>>>,
}

impl Proxy {
    /// A proxy to the server of `url` on a free loopback port.
    pub async fn start(url: &str) -> Self {
        let config: tokio_postgres::Config = url.parse().expect("a PostgreSQL URL");
        let host = match &config.get_hosts()[0] {
            tokio_postgres::config::Host::Tcp(host) => host.clone(),
            other => panic!("the test server is reached over TCP, not {other:?}"),
        };
        let port = config.get_ports().first().copied().unwrap_or(5432);
        let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
        let address = listener.local_addr().expect("address").to_string();
        let proxy = Self {
            address,
            upstream: format!("{host}:{port}"),
            accept: Mutex::new(None),
            links: Arc::new(Mutex::new(Vec::new())),
        };
        proxy.serve(listener);
        proxy
    }

    fn serve(&self, listener: TcpListener) {
        let upstream = self.upstream.clone();
        let links = Arc::clone(&self.links);
        let task = tokio::spawn(async move {
            while let Ok((mut inbound, _)) = listener.accept().await {
                let upstream = upstream.clone();
                let link = tokio::spawn(async move {
                    if let Ok(mut outbound) = TcpStream::connect(&upstream).await {
                        let _ = tokio::io::copy_bidirectional(&mut inbound, &mut outbound).await;
                    }
                });
                links.lock().expect("links").push(link);
            }
        });
        *self.accept.lock().expect("accept") = Some(task);
    }

    /// The outage: the listener closes (new connections are refused) and every
    /// open connection is dropped.
    pub fn cut(&self) {
        if let Some(task) = self.accept.lock().expect("accept").take() {
            task.abort();
        }
        for link in self.links.lock().expect("links").drain(..) {
            link.abort();
        }
    }

    /// The recovery: listening again on the same port.
    pub async fn restore(&self) {
        let address: std::net::SocketAddr = self.address.parse().expect("address");
        // The aborted accept task drops its listener on its next poll.
        let mut tries = 0;
        let listener = loop {
            let socket = TcpSocket::new_v4().expect("socket");
            socket.set_reuseaddr(true).expect("reuseaddr");
            match socket.bind(address) {
                Ok(()) => break socket.listen(64).expect("listen"),
                Err(_) if tries < 100 => {
                    tries += 1;
                    tokio::time::sleep(std::time::Duration::from_millis(20)).await;
                }
                Err(e) => panic!("rebind {address}: {e}"),
            }
        };
        self.serve(listener);
    }
}

impl Drop for Proxy {
    fn drop(&mut self) {
        self.cut();
    }
}
