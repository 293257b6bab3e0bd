//! What a client retries, and how: failures that may pass (the server away or restarting,
//! a broken stream) are retried with exponential backoff for the client's patience;
//! failures no retry can mend (a certificate the other side does not trust) end it.

use std::time::{Duration, Instant};

use tonic::{Code, Status};

pub(crate) const FIRST_BACKOFF: Duration = Duration::from_millis(100);
const MAX_BACKOFF: Duration = Duration::from_secs(5);

/// Exponential backoff (100 ms doubling to 5 s) while the server has been away for less
/// than the client's patience.
pub(crate) struct Backoff {
    since: Instant,
    pub(crate) pause: Duration,
    patience: Duration,
}

impl Backoff {
    pub(crate) fn new(patience: Duration) -> Self {
        Backoff { since: Instant::now(), pause: FIRST_BACKOFF, patience }
    }

    pub(crate) fn patient(&self) -> bool {
        self.since.elapsed() < self.patience
    }

    pub(crate) async fn wait(&mut self) {
        tokio::time::sleep(self.pause).await;
        self.pause = (self.pause * 2).min(MAX_BACKOFF);
    }
}

/// A certificate the other side does not trust, anywhere in `e`'s chain: no retry can
/// mend it (a CA that is not the federation's, the server refusing this client's
/// certificate, a name the server's certificate does not carry).
pub(crate) fn certificate_refused(e: &(dyn std::error::Error + 'static)) -> Option<String> {
    use rustls::{AlertDescription as A, Error as E};
    let mut next = Some(e);
    while let Some(err) = next {
        // tokio-rustls wraps rustls's error in an io::Error, whose `source` skips it.
        let inner = err
            .downcast_ref::<std::io::Error>()
            .and_then(|io| io.get_ref())
            .map(|i| i as &dyn std::error::Error);
        for candidate in [Some(err), inner].into_iter().flatten() {
            if let Some(tls) = candidate.downcast_ref::<E>() {
                let permanent = match tls {
                    E::InvalidCertificate(_) | E::NoCertificatesPresented => true,
                    E::AlertReceived(a) => matches!(
                        a,
                        A::BadCertificate
                            | A::UnsupportedCertificate
                            | A::CertificateRevoked
                            | A::CertificateExpired
                            | A::CertificateUnknown
                            | A::UnknownCA
                            | A::AccessDenied
                            | A::CertificateRequired
                    ),
                    _ => false,
                };
                if permanent {
                    return Some(tls.to_string());
                }
            }
        }
        next = err.source();
    }
    None
}

/// Failures worth retrying: the server is away or restarting, or the stream broke — but
/// never a refused certificate.
pub(crate) fn transient(status: &Status) -> bool {
    if certificate_refused(status).is_some() {
        return false;
    }
    matches!(
        status.code(),
        Code::Unavailable
            | Code::Unknown
            | Code::Cancelled
            | Code::DeadlineExceeded
            | Code::Aborted
            | Code::Internal
    )
}
