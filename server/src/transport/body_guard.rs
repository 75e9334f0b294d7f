//! Request bodies within a deadline and a size. A client that sends its headers and then
//! trickles the body would otherwise hold a connection, a request slot and a growing buffer
//! for as long as it likes (the header-read timeout ends at the headers).
//!
//! An HTTP body must arrive whole within `limits.body_read_timeout_s` of the handler
//! starting to read it. A gRPC request is a stream of length-prefixed messages that may
//! idle between messages (a `Drive` stream waits on the robot), so there the deadline runs
//! from a message's first byte to its last. `max_bytes` caps an HTTP body or each gRPC
//! message (used for requests that are not authenticated, which need almost none).
use crate::error::ServiceError;
use bytes::{Buf, Bytes};
use http_body::{Body, Frame, SizeHint};
use std::future::Future;
use std::pin::Pin;
use std::task::{Context, Poll};
use std::time::Duration;

/// How the body is framed, which decides what the deadline covers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Framing {
    /// One HTTP body: the deadline covers all of it.
    Whole,
    /// gRPC messages (1 flag byte, 4 length bytes, then the message): each message.
    GrpcMessages,
}

/// Why a body was cut off; the transports turn it into their error (see [`Self::error`]).
#[derive(Debug, Clone, thiserror::Error)]
pub enum BodyRefusal {
    #[error(
        "the request body did not arrive within {0:?} (limits.body_read_timeout_s); send it at once"
    )]
    TooSlow(Duration),
    #[error("the request body is larger than the {0} bytes this request may send")]
    TooLarge(usize),
}

impl BodyRefusal {
    pub fn error(&self) -> ServiceError {
        match self {
            Self::TooSlow(_) => ServiceError::invalid("body", self.to_string()),
            Self::TooLarge(_) => ServiceError::ResourceExhausted(self.to_string()),
        }
    }
}

/// `inner` read under the deadline and size (see the module's comment).
pub struct GuardedBody<B> {
    inner: B,
    framing: Framing,
    timeout: Duration,
    max_bytes: Option<usize>,
    /// Bytes of an HTTP body so far.
    read: usize,
    /// gRPC: bytes of the current message's prefix, and of its message still to come.
    prefix: [u8; 5],
    prefix_len: usize,
    remaining: usize,
    deadline: Option<Pin<Box<tokio::time::Sleep>>>,
    /// How a refusal reaches the reader: a `tonic::Status` for gRPC, the refusal itself for
    /// HTTP.
    to_error: fn(BodyRefusal) -> crate::error::BoxError,
    failed: bool,
}

impl<B> GuardedBody<B> {
    pub fn new(
        inner: B,
        framing: Framing,
        timeout: Duration,
        max_bytes: Option<usize>,
        to_error: fn(BodyRefusal) -> crate::error::BoxError,
    ) -> Self {
        Self {
            inner,
            framing,
            timeout,
            max_bytes,
            read: 0,
            prefix: [0; 5],
            prefix_len: 0,
            remaining: 0,
            deadline: None,
            to_error,
            failed: false,
        }
    }

    /// Follows the gRPC framing through `data`: whether a message is under way afterwards,
    /// or the first message over the size cap.
    fn track_messages(&mut self, mut data: &[u8]) -> Result<bool, BodyRefusal> {
        while !data.is_empty() {
            if self.remaining == 0 {
                let take = (5 - self.prefix_len).min(data.len());
                self.prefix[self.prefix_len..self.prefix_len + take].copy_from_slice(&data[..take]);
                self.prefix_len += take;
                data = &data[take..];
                if self.prefix_len == 5 {
                    self.prefix_len = 0;
                    let [_, a, b, c, d] = self.prefix;
                    self.remaining = u32::from_be_bytes([a, b, c, d]) as usize;
                    if let Some(max) = self.max_bytes.filter(|m| self.remaining > *m) {
                        return Err(BodyRefusal::TooLarge(max));
                    }
                }
            } else {
                let take = self.remaining.min(data.len());
                self.remaining -= take;
                data = &data[take..];
            }
        }
        Ok(self.prefix_len > 0 || self.remaining > 0)
    }

    fn refuse(
        &mut self,
        r: BodyRefusal,
    ) -> Poll<Option<Result<Frame<Bytes>, crate::error::BoxError>>> {
        self.failed = true;
        self.deadline = None;
        Poll::Ready(Some(Err((self.to_error)(r))))
    }
}

impl<B> Body for GuardedBody<B>
where
    B: Body<Data = Bytes> + Unpin,
    B::Error: Into<crate::error::BoxError>,
{
    type Data = Bytes;
    type Error = crate::error::BoxError;

    fn poll_frame(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, Self::Error>>> {
        let this = self.get_mut();
        if this.failed {
            return Poll::Ready(None);
        }
        if this.deadline.is_none() && this.framing == Framing::Whole {
            this.deadline = Some(Box::pin(tokio::time::sleep(this.timeout)));
        }
        if let Some(d) = this.deadline.as_mut()
            && d.as_mut().poll(cx).is_ready()
        {
            return this.refuse(BodyRefusal::TooSlow(this.timeout));
        }
        let frame = match Pin::new(&mut this.inner).poll_frame(cx) {
            Poll::Pending => return Poll::Pending,
            Poll::Ready(None) => {
                this.deadline = None;
                return Poll::Ready(None);
            }
            Poll::Ready(Some(Err(e))) => return Poll::Ready(Some(Err(e.into()))),
            Poll::Ready(Some(Ok(frame))) => frame,
        };
        if let Some(data) = frame.data_ref() {
            match this.framing {
                Framing::Whole => {
                    this.read += data.remaining();
                    if let Some(max) = this.max_bytes.filter(|m| this.read > *m) {
                        return this.refuse(BodyRefusal::TooLarge(max));
                    }
                }
                Framing::GrpcMessages => match this.track_messages(data.chunk()) {
                    Err(r) => return this.refuse(r),
                    Ok(true) if this.deadline.is_none() => {
                        this.deadline = Some(Box::pin(tokio::time::sleep(this.timeout)));
                    }
                    Ok(true) => {}
                    Ok(false) => this.deadline = None,
                },
            }
        }
        Poll::Ready(Some(Ok(frame)))
    }

    fn is_end_stream(&self) -> bool {
        self.failed || self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use http_body_util::BodyExt;

    fn refusal(e: BodyRefusal) -> crate::error::BoxError {
        Box::new(e)
    }

    /// A body that sends `chunks` with `gap` between them.
    fn trickle(
        chunks: Vec<&'static [u8]>,
        gap: Duration,
    ) -> http_body_util::StreamBody<
        impl futures::Stream<Item = Result<Frame<Bytes>, std::convert::Infallible>> + Unpin,
    > {
        let s = futures::stream::iter(chunks).then(move |c| async move {
            tokio::time::sleep(gap).await;
            Ok(Frame::data(Bytes::from_static(c)))
        });
        http_body_util::StreamBody::new(Box::pin(s))
    }

    use futures::StreamExt;

    fn guarded<B>(body: B, framing: Framing, ms: u64, cap: Option<usize>) -> GuardedBody<B> {
        GuardedBody::new(body, framing, Duration::from_millis(ms), cap, refusal)
    }

    #[tokio::test]
    async fn a_slow_http_body_is_cut_off_at_its_deadline() {
        let body = trickle(vec![b"a"; 50], Duration::from_millis(20));
        let g = guarded(body, Framing::Whole, 200, None);
        let started = std::time::Instant::now();
        let err = g.collect().await.err().unwrap();
        assert!(err.to_string().contains("did not arrive"), "{err}");
        assert!(started.elapsed() < Duration::from_millis(400));
        // Quick enough: read whole.
        let body = trickle(vec![b"a"; 5], Duration::from_millis(5));
        let g = guarded(body, Framing::Whole, 2000, None);
        assert_eq!(g.collect().await.unwrap().to_bytes().len(), 5);
        let body = trickle(vec![b"abcdef"; 3], Duration::ZERO);
        let g = guarded(body, Framing::Whole, 2000, Some(10));
        let err = g.collect().await.err().unwrap();
        assert!(
            err.to_string().contains("larger than the 10 bytes"),
            "{err}"
        );
    }

    #[tokio::test]
    async fn grpc_messages_may_idle_between_but_not_within() {
        // Two whole messages with a pause between them longer than the deadline.
        let msg: &'static [u8] = &[0, 0, 0, 0, 2, 7, 7];
        let body = trickle(vec![msg, msg], Duration::from_millis(300));
        let g = guarded(body, Framing::GrpcMessages, 200, None);
        assert_eq!(g.collect().await.unwrap().to_bytes().len(), 14);
        // One message whose halves are further apart than the deadline.
        let body = trickle(vec![&[0, 0, 0, 0, 2, 7], &[7]], Duration::from_millis(300));
        let g = guarded(body, Framing::GrpcMessages, 200, None);
        assert!(g.collect().await.is_err());
        // A declared length over the cap is refused from its prefix.
        let body = trickle(vec![&[0, 0, 1, 0, 0]], Duration::ZERO);
        let g = guarded(body, Framing::GrpcMessages, 1000, Some(1024));
        let err = g.collect().await.err().unwrap();
        assert!(err.to_string().contains("1024"), "{err}");
    }
}
