//! One open ADB stream, device side, as a byte pipe: what the host WRTEs is read with
//! [`Read`] (each WRTE acknowledged with OKAY once taken, so the host's flow control holds),
//! and what the service writes goes out on [`Write::flush`] as WRTEs of at most the
//! connection's payload size, each waiting for the host's OKAY before the next.

use std::collections::VecDeque;
use std::io::{self, Read, Write};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::time::Duration;

use super::wire::{Message, A_CLSE, A_OKAY, A_WRTE};
use super::{send, Writer};

/// How long a stream waits for the host to acknowledge a WRTE before giving up on it.
const ACK_TIMEOUT: Duration = Duration::from_secs(30);

/// What a stream thread hears from the host.
pub(super) enum StreamEvent {
    Okay,
    Data(Vec<u8>),
    Close,
}

pub(super) struct Stream<'a> {
    w: &'a Writer,
    local: u32,
    remote: u32,
    max_payload: usize,
    rx: &'a Receiver<StreamEvent>,
    input: VecDeque<u8>,
    output: Vec<u8>,
    /// The host closed the stream (or the connection is gone).
    closed: bool,
}

impl<'a> Stream<'a> {
    pub(super) fn new(
        w: &'a Writer,
        local: u32,
        remote: u32,
        max_payload: usize,
        rx: &'a Receiver<StreamEvent>,
    ) -> Stream<'a> {
        Stream {
            w,
            local,
            remote,
            max_payload,
            rx,
            input: VecDeque::new(),
            output: Vec::new(),
            closed: false,
        }
    }

    /// Accepts the open (OKAY with our id).
    pub(super) fn accept(&self) -> io::Result<()> {
        send(
            self.w,
            &Message::new(A_OKAY, self.local, self.remote, Vec::new()),
        )
    }

    /// Closes the stream: first, or in answer to the host's CLSE, as adbd's local socket
    /// shuts its remote peer down with a CLSE either way (adb-shell waits for that answer).
    pub(super) fn close(mut self) -> io::Result<()> {
        self.flush()?;
        send(
            self.w,
            &Message::new(A_CLSE, self.local, self.remote, Vec::new()),
        )
    }

    /// Takes host data (acknowledged) into the input buffer; notes a close.
    fn take(&mut self, event: StreamEvent) -> io::Result<bool> {
        match event {
            StreamEvent::Data(d) => {
                send(
                    self.w,
                    &Message::new(A_OKAY, self.local, self.remote, Vec::new()),
                )?;
                self.input.extend(d);
                Ok(false)
            }
            StreamEvent::Okay => Ok(true),
            StreamEvent::Close => {
                self.closed = true;
                Ok(false)
            }
        }
    }

    /// Sends one WRTE and waits for its OKAY; false when the stream ended meanwhile.
    fn write_chunk(&mut self, chunk: &[u8]) -> io::Result<bool> {
        send(
            self.w,
            &Message::new(A_WRTE, self.local, self.remote, chunk.to_vec()),
        )?;
        loop {
            match self.rx.recv_timeout(ACK_TIMEOUT) {
                Ok(e) => {
                    if self.take(e)? {
                        return Ok(true);
                    }
                    if self.closed {
                        return Ok(false);
                    }
                }
                Err(RecvTimeoutError::Disconnected) => {
                    self.closed = true;
                    return Ok(false);
                }
                Err(RecvTimeoutError::Timeout) => {
                    return Err(io::Error::new(
                        io::ErrorKind::TimedOut,
                        "the host did not acknowledge a WRTE",
                    ))
                }
            }
        }
    }
}

impl Read for Stream<'_> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        while self.input.is_empty() && !self.closed {
            match self.rx.recv() {
                Ok(e) => {
                    // An OKAY here acknowledges nothing outstanding: ignored.
                    self.take(e)?;
                }
                Err(_) => self.closed = true,
            }
        }
        let n = buf.len().min(self.input.len());
        for (b, x) in buf.iter_mut().zip(self.input.drain(..n)) {
            *b = x;
        }
        Ok(n)
    }
}

impl Write for Stream<'_> {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        if self.closed {
            return Err(io::Error::new(
                io::ErrorKind::BrokenPipe,
                "the host closed the stream",
            ));
        }
        self.output.extend_from_slice(buf);
        Ok(buf.len())
    }

    fn flush(&mut self) -> io::Result<()> {
        let out = std::mem::take(&mut self.output);
        for chunk in out.chunks(self.max_payload) {
            if self.closed || !self.write_chunk(chunk)? {
                return Ok(());
            }
        }
        Ok(())
    }
}
