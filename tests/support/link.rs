//! A TCP link between two hosts that a test can break: a relay on loopback that forwards each
//! connection made to it to `upstream`, and, when told, breaks every connection it carries
//! (what was in flight in it is lost, as on a real link going down) while accepting new ones,
//! so that the hosts reconnect.

use std::io::{Read, Write};
use std::net::{Shutdown, TcpListener, TcpStream};
use std::sync::{Arc, Mutex};

pub struct Link {
    /// Where the hosts connect to reach `upstream`.
    pub port: u16,
    /// Both ends of every connection carried now.
    carried: Arc<Mutex<Vec<TcpStream>>>,
}

impl Link {
    pub fn to(upstream: u16) -> Self {
        let listener = TcpListener::bind("127.0.0.1:0").expect("a loopback port");
        let port = listener.local_addr().unwrap().port();
        let carried = Arc::new(Mutex::new(Vec::new()));
        let streams = carried.clone();
        // The relay's threads end with the test process.
        std::thread::spawn(move || {
            for inbound in listener.incoming().flatten() {
                let Ok(outbound) = TcpStream::connect(("127.0.0.1", upstream)) else {
                    continue;
                };
                let mut carried = streams.lock().unwrap();
                for stream in [&inbound, &outbound] {
                    carried.push(stream.try_clone().unwrap());
                }
                forward(inbound.try_clone().unwrap(), outbound.try_clone().unwrap());
                forward(outbound, inbound);
            }
        });
        Self { port, carried }
    }

    /// Breaks every connection carried now; returns how many there were.
    pub fn cut(&self) -> usize {
        let mut carried = self.carried.lock().unwrap();
        for stream in carried.iter() {
            let _ = stream.shutdown(Shutdown::Both);
        }
        let cut = carried.len() / 2;
        carried.clear();
        cut
    }
}

/// Copies `from` into `to` until either closes.
fn forward(mut from: TcpStream, mut to: TcpStream) {
    std::thread::spawn(move || {
        let mut buffer = [0u8; 16 * 1024];
        while let Ok(n @ 1..) = from.read(&mut buffer) {
            if to.write_all(&buffer[..n]).is_err() {
                break;
            }
        }
        let _ = to.shutdown(Shutdown::Both);
        let _ = from.shutdown(Shutdown::Both);
    });
}
