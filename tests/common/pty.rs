//! A pseudo-terminal standing in for a serial device, and the lines such a device sends.

use std::fs::File;
use std::io::Write;
use std::os::fd::FromRawFd;
use std::path::Path;

use calflow::io::serial::BadInputSnapshot;

/// The device side of a pty pair (`master`) and the slave kept open in raw mode until the
/// source has opened it, so nothing written early is echoed or cooked.
pub struct Device {
    master: File,
    _slave: File,
}

impl Device {
    /// A new pty pair whose slave `link` points to (replacing any old link atomically).
    pub fn plug(link: &Path) -> Device {
        let (mut master, mut slave) = (-1, -1);
        let mut name = [0 as libc::c_char; 128];
        // SAFETY: the out-pointers are valid; `name` is larger than any pty path.
        let rc = unsafe {
            libc::openpty(
                &mut master,
                &mut slave,
                name.as_mut_ptr(),
                std::ptr::null(),
                std::ptr::null(),
            )
        };
        assert_eq!(rc, 0, "openpty: {}", std::io::Error::last_os_error());
        // A process the test starts must not inherit the device: a master held open there
        // would keep the slave from hanging up when the device is unplugged.
        for fd in [master, slave] {
            // SAFETY: `fd` is a descriptor openpty just opened.
            assert_eq!(
                unsafe { libc::fcntl(fd, libc::F_SETFD, libc::FD_CLOEXEC) },
                0
            );
        }
        // SAFETY: openpty returned two fresh descriptors that we now own.
        let (master, slave) = unsafe { (File::from_raw_fd(master), File::from_raw_fd(slave)) };
        // SAFETY: `name` was NUL-terminated by openpty.
        let path = unsafe { std::ffi::CStr::from_ptr(name.as_ptr()) };
        make_raw(&slave);
        let temporary = link.with_extension("new");
        std::os::unix::fs::symlink(path.to_str().expect("pty path"), &temporary).expect("symlink");
        std::fs::rename(&temporary, link).expect("re-point the link");
        Device {
            master,
            _slave: slave,
        }
    }

    /// Like pulling the cable: the device node goes first (so that a reopen cannot reach a
    /// pty another test has since been given the number of), then both ends close.
    pub fn unplug(self, link: &Path) {
        std::fs::remove_file(link).expect("remove the link");
    }

    pub fn write(&mut self, bytes: &[u8]) {
        self.master.write_all(bytes).expect("write to the pty");
    }
}

fn make_raw(tty: &File) {
    use std::os::fd::AsRawFd;
    // SAFETY: termios is plain data filled by tcgetattr before use.
    unsafe {
        let mut termios: libc::termios = std::mem::zeroed();
        assert_eq!(libc::tcgetattr(tty.as_raw_fd(), &mut termios), 0);
        libc::cfmakeraw(&mut termios);
        assert_eq!(libc::tcsetattr(tty.as_raw_fd(), libc::TCSANOW, &termios), 0);
    }
}

/// The values of good line `k`, exact in decimal.
pub fn axes(k: u64) -> [f64; 3] {
    [
        k as f64 * 0.001,
        -(k as f64) * 0.5,
        9.80665 + (k % 7) as f64 * 0.125,
    ]
}

/// `n` good lines `t,ax,ay,az`, good line `k` at device time `time(k)`, after a header and with
/// a bad line of a known kind after every 10th; the bad counts expected.
pub fn text_stream(n: u64, time: impl Fn(u64) -> String) -> (Vec<u8>, BadInputSnapshot) {
    let mut text = String::from("t,ax,ay,az\n");
    let mut bad = BadInputSnapshot::default();
    for k in 0..n {
        let a = axes(k);
        text += &format!("{},{:?},{:?},{:?}\n", time(k), a[0], a[1], a[2]);
        match k % 50 {
            9 => {
                text += "123,4.5\n";
                bad.field_count += 1;
            }
            19 => {
                text += &format!("{},1.0,x,2.0\n", time(k));
                bad.parse += 1;
            }
            29 => {
                // Two lines behind the line before: dropped, not a device restart.
                text += &format!("{},0,0,0\n", time(k - 2));
                bad.time_backwards += 1;
            }
            39 => {
                text += &"9".repeat(400);
                text += "\n";
                bad.overlong += 1;
            }
            49 => {
                text += "Sensor ready!\n";
                bad.header += 1;
            }
            _ => {}
        }
    }
    (text.into_bytes(), bad)
}
