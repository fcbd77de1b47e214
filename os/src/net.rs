//! Batches of UDP datagrams: everything waiting on a socket in one `recvmmsg(2)`, several
//! datagrams to one address in one `sendmmsg(2)`. For a loop that handles tens of small
//! datagrams a tick (the simulated robot's CAN buses over UDP multicast), where one system call
//! per datagram is most of the tick's time. Nothing here allocates after [`RecvBatch::new`].
//!
//! With [`enable_receive_timestamps`] on the socket, each datagram of a batch comes with the
//! instant the kernel received it (`SO_TIMESTAMPNS`, on `CLOCK_REALTIME`): when a datagram
//! arrived, not when the loop got round to it.

use std::net::{Ipv4Addr, SocketAddrV4};
use std::os::fd::RawFd;

/// Room for up to `N` received datagrams of up to `B` bytes each, with their IPv4 sources.
pub struct RecvBatch<const N: usize, const B: usize> {
    bufs: Box<[[u8; B]; N]>,
    lens: [usize; N],
    truncated: [bool; N],
    from: [Option<SocketAddrV4>; N],
    /// The kernel's receive instant (`CLOCK_REALTIME`, ns), when the socket gives it.
    stamps: [Option<u64>; N],
    count: usize,
}

impl<const N: usize, const B: usize> std::fmt::Debug for RecvBatch<N, B> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RecvBatch")
            .field("capacity", &N)
            .field("count", &self.count)
            .finish()
    }
}

impl<const N: usize, const B: usize> Default for RecvBatch<N, B> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const N: usize, const B: usize> RecvBatch<N, B> {
    /// An empty batch (its buffers allocated here, once).
    pub fn new() -> Self {
        Self {
            bufs: Box::new([[0u8; B]; N]),
            lens: [0; N],
            truncated: [false; N],
            from: [None; N],
            stamps: [None; N],
            count: 0,
        }
    }

    /// Datagrams of the last [`recv_batch`].
    pub fn len(&self) -> usize {
        self.count
    }

    /// True when the last [`recv_batch`] received nothing.
    pub fn is_empty(&self) -> bool {
        self.count == 0
    }

    /// Datagram `i` of the last [`recv_batch`]: its bytes (`None` when it was longer than `B`
    /// and cut) and its source (`None` when not IPv4).
    pub fn get(&self, i: usize) -> (Option<&[u8]>, Option<SocketAddrV4>) {
        if i >= self.count {
            return (None, None);
        }
        let data = (!self.truncated[i]).then(|| &self.bufs[i][..self.lens[i]]);
        (data, self.from[i])
    }

    /// The instant the kernel received datagram `i` of the last [`recv_batch`], on
    /// `CLOCK_REALTIME` (ns; [`crate::time::realtime_to_monotonic`] brings it to the stack's
    /// clock): `None` without [`enable_receive_timestamps`] on the socket.
    pub fn stamp(&self, i: usize) -> Option<u64> {
        if i >= self.count {
            return None;
        }
        self.stamps[i]
    }
}

/// Asks the kernel to stamp every datagram received on `fd` with its arrival instant
/// (`SO_TIMESTAMPNS`), which [`recv_batch`] then reports ([`RecvBatch::stamp`]). When no
/// socket on the machine had asked for it before, the kernel turns its stamping on from a work
/// queue, within milliseconds: a datagram that arrives before then is stamped when it is read.
pub fn enable_receive_timestamps(fd: RawFd) -> std::io::Result<()> {
    let on: libc::c_int = 1;
    // SAFETY: SO_TIMESTAMPNS takes a c_int.
    unsafe { set_socket_option(fd, libc::SO_TIMESTAMPNS, &on) }
}

/// `setsockopt(fd, SOL_SOCKET, name, value)`.
///
/// # Safety
/// `T` must be the type the kernel reads for `name` (a plain C value, copied by the kernel).
unsafe fn set_socket_option<T>(fd: RawFd, name: libc::c_int, value: &T) -> std::io::Result<()> {
    // SAFETY: `value` is alive and `size_of::<T>()` bytes long for the call; the kernel copies
    // it; the caller vouches for its type.
    let r = unsafe {
        libc::setsockopt(
            fd,
            libc::SOL_SOCKET,
            name,
            (value as *const T).cast(),
            std::mem::size_of::<T>() as libc::socklen_t,
        )
    };
    if r < 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(())
}

/// Room for one `SCM_TIMESTAMPNS` control message (a `cmsghdr` and a `timespec`, 32 bytes on
/// 64-bit Linux), aligned for `cmsghdr`, with room to spare for another the socket may add.
const CONTROL_WORDS: usize = 8;

/// The `SCM_TIMESTAMPNS` stamp among the control messages of `hdr`, ns.
fn receive_stamp(hdr: &libc::msghdr) -> Option<u64> {
    // SAFETY: `hdr`'s control pointer and length are what the kernel left after the call: its
    // control messages inside our buffer; CMSG_FIRSTHDR / CMSG_NXTHDR stay inside that length.
    unsafe {
        let mut c = libc::CMSG_FIRSTHDR(hdr);
        while !c.is_null() {
            if (*c).cmsg_level == libc::SOL_SOCKET && (*c).cmsg_type == libc::SCM_TIMESTAMPNS {
                let ts = std::ptr::read_unaligned(libc::CMSG_DATA(c).cast::<libc::timespec>());
                return (ts.tv_sec >= 0 && ts.tv_nsec >= 0)
                    .then(|| ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64);
            }
            c = libc::CMSG_NXTHDR(hdr, c);
        }
    }
    None
}

fn sockaddr_v4(a: &SocketAddrV4) -> libc::sockaddr_in {
    libc::sockaddr_in {
        sin_family: libc::AF_INET as libc::sa_family_t,
        sin_port: a.port().to_be(),
        sin_addr: libc::in_addr {
            s_addr: u32::from(*a.ip()).to_be(),
        },
        sin_zero: [0; 8],
    }
}

fn from_sockaddr(s: &libc::sockaddr_in, len: libc::socklen_t) -> Option<SocketAddrV4> {
    if (len as usize) < std::mem::size_of::<libc::sockaddr_in>()
        || i32::from(s.sin_family) != libc::AF_INET
    {
        return None;
    }
    Some(SocketAddrV4::new(
        Ipv4Addr::from(u32::from_be(s.sin_addr.s_addr)),
        u16::from_be(s.sin_port),
    ))
}

/// Receives what is waiting on the datagram socket `fd`, up to `max` (at most `N`) datagrams, in
/// one call, without waiting (`MSG_DONTWAIT`); the rest stays queued in the socket. The number
/// received (0: none waiting, or `max` 0); `EINTR` is retried.
pub fn recv_batch<const N: usize, const B: usize>(
    fd: RawFd,
    batch: &mut RecvBatch<N, B>,
    max: usize,
) -> std::io::Result<usize> {
    batch.count = 0;
    let want = max.min(N);
    if want == 0 {
        return Ok(0);
    }
    // SAFETY: all-zero is a valid value of these plain C structs.
    let mut names: [libc::sockaddr_in; N] = unsafe { std::mem::zeroed() };
    let mut iov: [libc::iovec; N] = core::array::from_fn(|i| libc::iovec {
        iov_base: batch.bufs[i].as_mut_ptr().cast(),
        iov_len: B,
    });
    let mut control = [[0u64; CONTROL_WORDS]; N];
    // SAFETY: as above.
    let mut msgs: [libc::mmsghdr; N] = unsafe { std::mem::zeroed() };
    for i in 0..N {
        msgs[i].msg_hdr.msg_name = (&mut names[i] as *mut libc::sockaddr_in).cast();
        msgs[i].msg_hdr.msg_namelen = std::mem::size_of::<libc::sockaddr_in>() as libc::socklen_t;
        msgs[i].msg_hdr.msg_iov = &mut iov[i];
        msgs[i].msg_hdr.msg_iovlen = 1;
        msgs[i].msg_hdr.msg_control = control[i].as_mut_ptr().cast();
        msgs[i].msg_hdr.msg_controllen = std::mem::size_of::<[u64; CONTROL_WORDS]>() as _;
    }
    let n = loop {
        // SAFETY: `msgs` holds N headers whose name, iovec and control pointers point into
        // `names`, `iov`, `control` and the batch's buffers, all alive and unaliased for the
        // call; the kernel writes at most `iov_len` bytes into each buffer, `msg_namelen` into
        // each name and `msg_controllen` into each control buffer.
        let r = unsafe {
            libc::recvmmsg(
                fd,
                msgs.as_mut_ptr(),
                want as libc::c_uint,
                libc::MSG_DONTWAIT,
                std::ptr::null_mut(),
            )
        };
        if r >= 0 {
            break r as usize;
        }
        let e = std::io::Error::last_os_error();
        match e.kind() {
            std::io::ErrorKind::Interrupted => continue,
            std::io::ErrorKind::WouldBlock => return Ok(0),
            _ => return Err(e),
        }
    };
    for (i, m) in msgs.iter().enumerate().take(n) {
        batch.lens[i] = (m.msg_len as usize).min(B);
        batch.truncated[i] = m.msg_hdr.msg_flags & libc::MSG_TRUNC != 0;
        batch.from[i] = from_sockaddr(&names[i], m.msg_hdr.msg_namelen);
        batch.stamps[i] = receive_stamp(&m.msg_hdr);
    }
    batch.count = n;
    Ok(n)
}

/// Sends each of `datagrams` to `dest` from the datagram socket `fd`, in order, with as few
/// `sendmmsg` calls as it takes (at most 16 datagrams a call). Returns the number sent; an error
/// after some were sent ends the sending there.
pub fn send_batch(fd: RawFd, dest: &SocketAddrV4, datagrams: &[&[u8]]) -> std::io::Result<usize> {
    const CHUNK: usize = 16;
    let mut name = sockaddr_v4(dest);
    let mut sent = 0;
    while sent < datagrams.len() {
        let chunk = &datagrams[sent..(sent + CHUNK).min(datagrams.len())];
        let mut iov: [libc::iovec; CHUNK] = core::array::from_fn(|i| libc::iovec {
            iov_base: chunk
                .get(i)
                .map_or(std::ptr::null_mut(), |d| d.as_ptr().cast_mut().cast()),
            iov_len: chunk.get(i).map_or(0, |d| d.len()),
        });
        // SAFETY: all-zero is a valid value of this plain C struct.
        let mut msgs: [libc::mmsghdr; CHUNK] = unsafe { std::mem::zeroed() };
        for i in 0..chunk.len() {
            msgs[i].msg_hdr.msg_name = (&mut name as *mut libc::sockaddr_in).cast();
            msgs[i].msg_hdr.msg_namelen =
                std::mem::size_of::<libc::sockaddr_in>() as libc::socklen_t;
            msgs[i].msg_hdr.msg_iov = &mut iov[i];
            msgs[i].msg_hdr.msg_iovlen = 1;
        }
        // SAFETY: the first `chunk.len()` headers point at `name` and at iovecs over the
        // caller's datagrams, alive for the call; the kernel only reads them.
        let r = unsafe { libc::sendmmsg(fd, msgs.as_mut_ptr(), chunk.len() as libc::c_uint, 0) };
        if r < 0 {
            let e = std::io::Error::last_os_error();
            if e.kind() == std::io::ErrorKind::Interrupted {
                continue;
            }
            if sent > 0 {
                return Ok(sent);
            }
            return Err(e);
        }
        if r == 0 {
            break;
        }
        sent += r as usize;
    }
    Ok(sent)
}

/// Makes the kernel drop every datagram from `source` that arrives on the UDP socket `fd`,
/// before it is queued: a classic BPF socket filter on the UDP source port and the IPv4 source
/// address. For a multicast member that also sends to its group with loopback on (the
/// simulated drives on a bus shared with the CAN driver): its own datagrams cost no copy, no
/// slot in a batch and no system call.
///
/// The program: `ldh [0]` (a UDP socket's filter sees the packet from the UDP header: the source
/// port), not `source`'s port -> accept; `ld [SKF_NET_OFF + 12]` (the IPv4 header's source
/// address), not `source`'s address -> accept; else drop.
pub fn drop_datagrams_from(fd: RawFd, source: &SocketAddrV4) -> std::io::Result<()> {
    let stmt = |code: u32, k: u32| libc::sock_filter {
        code: code as u16,
        jt: 0,
        jf: 0,
        k,
    };
    let jeq = |k: u32, jt: u8, jf: u8| libc::sock_filter {
        code: (libc::BPF_JMP | libc::BPF_JEQ | libc::BPF_K) as u16,
        jt,
        jf,
        k,
    };
    let mut prog = [
        stmt(libc::BPF_LD | libc::BPF_H | libc::BPF_ABS, 0),
        jeq(u32::from(source.port()), 0, 3),
        stmt(
            libc::BPF_LD | libc::BPF_W | libc::BPF_ABS,
            (libc::SKF_NET_OFF + 12) as u32,
        ),
        jeq(u32::from(*source.ip()), 0, 1),
        stmt(libc::BPF_RET | libc::BPF_K, 0),
        stmt(libc::BPF_RET | libc::BPF_K, u32::MAX),
    ];
    let fprog = libc::sock_fprog {
        len: prog.len() as u16,
        filter: prog.as_mut_ptr(),
    };
    // SAFETY: SO_ATTACH_FILTER takes a sock_fprog; it points at `prog`, alive for the call,
    // and the kernel copies the program.
    unsafe { set_socket_option(fd, libc::SO_ATTACH_FILTER, &fprog) }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::net::UdpSocket;
    use std::os::fd::AsRawFd;

    fn pair() -> (UdpSocket, UdpSocket, SocketAddrV4) {
        let rx = UdpSocket::bind("127.0.0.1:0").unwrap();
        rx.set_nonblocking(true).unwrap();
        let tx = UdpSocket::bind("127.0.0.1:0").unwrap();
        let dest = match rx.local_addr().unwrap() {
            std::net::SocketAddr::V4(a) => a,
            _ => unreachable!(),
        };
        (rx, tx, dest)
    }

    #[test]
    fn datagrams_from_the_filtered_source_never_arrive_and_the_others_do() {
        let (rx, tx, dest) = pair();
        let other = UdpSocket::bind("127.0.0.1:0").unwrap();
        let own = match tx.local_addr().unwrap() {
            std::net::SocketAddr::V4(a) => a,
            _ => unreachable!(),
        };
        drop_datagrams_from(rx.as_raw_fd(), &own).unwrap();
        for i in 0..10u8 {
            tx.send_to(&[i], dest).unwrap();
            other.send_to(&[100 + i], dest).unwrap();
        }
        // A sender on the same port of another address is not filtered: 127.0.0.2 has it.
        let same_port = UdpSocket::bind(SocketAddrV4::new(Ipv4Addr::new(127, 0, 0, 2), own.port()));
        if let Ok(s) = &same_port {
            s.send_to(&[200], dest).unwrap();
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
        let mut batch = RecvBatch::<32, 16>::new();
        let n = recv_batch(rx.as_raw_fd(), &mut batch, 32).unwrap();
        let mut got: Vec<u8> = (0..n).map(|i| batch.get(i).0.unwrap()[0]).collect();
        got.sort_unstable();
        let mut want: Vec<u8> = (100..110).collect();
        if same_port.is_ok() {
            want.push(200);
        }
        assert_eq!(got, want, "only the other senders' datagrams");
        assert!((0..n).all(|i| batch.get(i).1 != Some(own)));
    }

    #[test]
    fn a_batch_sent_is_received_whole_in_order_with_its_source() {
        let (rx, tx, dest) = pair();
        let data: Vec<Vec<u8>> = (0..20u8).map(|i| vec![i; 1 + i as usize]).collect();
        let refs: Vec<&[u8]> = data.iter().map(Vec::as_slice).collect();
        assert_eq!(send_batch(tx.as_raw_fd(), &dest, &refs).unwrap(), 20);
        let mut batch = RecvBatch::<8, 64>::new();
        let src = match tx.local_addr().unwrap() {
            std::net::SocketAddr::V4(a) => a,
            _ => unreachable!(),
        };
        let mut got = Vec::new();
        for _ in 0..100 {
            let n = recv_batch(rx.as_raw_fd(), &mut batch, 8).unwrap();
            assert!(n <= 8);
            for i in 0..n {
                let (d, from) = batch.get(i);
                assert_eq!(from, Some(src));
                got.push(d.unwrap().to_vec());
            }
            if got.len() == 20 {
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
        assert_eq!(got, data);
        assert_eq!(
            recv_batch(rx.as_raw_fd(), &mut batch, 8).unwrap(),
            0,
            "nothing left"
        );
        assert!(batch.is_empty());
    }

    #[test]
    fn a_datagram_longer_than_the_buffer_is_reported_cut() {
        let (rx, tx, dest) = pair();
        let long = [7u8; 100];
        assert_eq!(
            send_batch(tx.as_raw_fd(), &dest, &[&long[..], &[1, 2]]).unwrap(),
            2
        );
        let mut batch = RecvBatch::<4, 16>::new();
        let mut seen = Vec::new();
        for _ in 0..100 {
            let n = recv_batch(rx.as_raw_fd(), &mut batch, 4).unwrap();
            for i in 0..n {
                seen.push(batch.get(i).0.map(<[u8]>::to_vec));
            }
            if seen.len() == 2 {
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
        assert_eq!(seen, [None, Some(vec![1, 2])]);
    }

    #[test]
    fn at_most_max_are_taken_and_the_rest_stays_queued() {
        let (rx, tx, dest) = pair();
        let data: Vec<[u8; 1]> = (0..5u8).map(|i| [i]).collect();
        let refs: Vec<&[u8]> = data.iter().map(|d| &d[..]).collect();
        assert_eq!(send_batch(tx.as_raw_fd(), &dest, &refs).unwrap(), 5);
        std::thread::sleep(std::time::Duration::from_millis(20));
        let mut batch = RecvBatch::<8, 8>::new();
        assert_eq!(recv_batch(rx.as_raw_fd(), &mut batch, 2).unwrap(), 2);
        assert_eq!(batch.get(1).0, Some(&[1u8][..]));
        assert_eq!(recv_batch(rx.as_raw_fd(), &mut batch, 8).unwrap(), 3);
        assert_eq!(batch.get(0).0, Some(&[2u8][..]));
        assert_eq!(recv_batch(rx.as_raw_fd(), &mut batch, 0).unwrap(), 0);
    }

    #[test]
    fn each_datagram_carries_the_instant_the_kernel_received_it() {
        let (rx, tx, dest) = pair();
        let mut batch = RecvBatch::<8, 8>::new();
        // Not asked for: no stamps.
        tx.send_to(&[1], dest).unwrap();
        std::thread::sleep(std::time::Duration::from_millis(5));
        assert_eq!(recv_batch(rx.as_raw_fd(), &mut batch, 8).unwrap(), 1);
        assert_eq!(batch.stamp(0), None);
        enable_receive_timestamps(rx.as_raw_fd()).unwrap();
        // The kernel turns its receive stamping on from a work queue: until then a datagram is
        // stamped when it is read (the first socket on the machine to ask for it waits).
        std::thread::sleep(std::time::Duration::from_millis(100));
        let off = crate::time::realtime_offset_ns();
        let sent0 = crate::time::monotonic_ns();
        tx.send_to(&[2], dest).unwrap();
        let sent1 = crate::time::monotonic_ns();
        // Taken well after it arrived: the stamp is the arrival, not the reading.
        std::thread::sleep(std::time::Duration::from_millis(30));
        tx.send_to(&[3], dest).unwrap();
        let sent2 = crate::time::monotonic_ns();
        std::thread::sleep(std::time::Duration::from_millis(5));
        let read = crate::time::monotonic_ns();
        assert_eq!(recv_batch(rx.as_raw_fd(), &mut batch, 8).unwrap(), 2);
        let at = |i: usize| crate::time::realtime_to_monotonic(batch.stamp(i).unwrap(), off);
        // Loopback delivers within the send call; 1 ms of slack for a clock step or a stall.
        assert!(
            at(0) + 1_000_000 >= sent0 && at(0) <= sent1 + 1_000_000,
            "{sent0} <= {} <= {sent1}",
            at(0)
        );
        assert!(at(1) > at(0) + 20_000_000, "the second 30 ms later");
        assert!(at(1) <= sent2 + 1_000_000 && at(1) + 5_000_000 < read);
        assert_eq!(batch.stamp(2), None, "past the batch");
    }

    #[test]
    fn a_bad_descriptor_is_an_error() {
        let mut batch = RecvBatch::<2, 8>::new();
        assert!(recv_batch(-1, &mut batch, 2).is_err());
        assert!(enable_receive_timestamps(-1).is_err());
        assert!(send_batch(-1, &SocketAddrV4::new(Ipv4Addr::LOCALHOST, 9), &[&[1]]).is_err());
    }
}
