//! Credentials of a federation: one CA, the server's certificate and one certificate per
//! client slot (`robofl certs`). A client's slot is the Common Name of the certificate it
//! authenticated with, `robofl-client-<K>`: the CA vouches for the binding, so the server
//! needs no list of clients, and a client cannot claim any slot but its own.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use rcgen::{
    BasicConstraints, CertificateParams, DistinguishedName, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer,
    KeyPair, KeyUsagePurpose,
};
use tonic::transport::{Certificate, ClientTlsConfig, Identity, ServerTlsConfig};

use robofl_data::atomic_file::write_atomically;

const CLIENT_CN_PREFIX: &str = "robofl-client-";
pub const CA_CERT: &str = "ca.crt";
const CA_KEY: &str = "ca.key";
pub const SERVER_CERT: &str = "server.crt";
pub const SERVER_KEY: &str = "server.key";

#[derive(Debug, thiserror::Error)]
pub enum CertError {
    #[error("{file}: {message}")]
    File { file: PathBuf, message: String },
    #[error("certificate generation failed: {0}")]
    Generate(#[from] rcgen::Error),
}

fn file_error(file: &Path, e: impl std::fmt::Display) -> CertError {
    CertError::File { file: file.to_path_buf(), message: e.to_string() }
}

fn read(file: &Path) -> Result<String, CertError> {
    std::fs::read_to_string(file).map_err(|e| file_error(file, e))
}

fn write(file: &Path, text: &str) -> Result<(), CertError> {
    write_atomically(file, text.as_bytes()).map_err(|e| file_error(file, e))
}

pub fn client_cert_file(dir: &Path, slot: usize) -> PathBuf {
    dir.join(format!("client_{slot}.crt"))
}

pub fn client_key_file(dir: &Path, slot: usize) -> PathBuf {
    dir.join(format!("client_{slot}.key"))
}

/// What [`issue_credentials`] wrote.
#[derive(Debug, Default)]
pub struct Issued {
    pub created_ca: bool,
    pub files: Vec<PathBuf>,
}

fn leaf_params(
    common_name: &str,
    names: &[String],
    purpose: ExtendedKeyUsagePurpose,
) -> Result<CertificateParams, CertError> {
    let mut params = CertificateParams::new(names.to_vec())?;
    let mut dn = DistinguishedName::new();
    dn.push(DnType::CommonName, common_name);
    params.distinguished_name = dn;
    params.key_usages = vec![KeyUsagePurpose::DigitalSignature, KeyUsagePurpose::KeyEncipherment];
    params.extended_key_usages = vec![purpose];
    params.not_before = rcgen::date_time_ymd(2024, 1, 1);
    params.not_after = rcgen::date_time_ymd(2036, 1, 1);
    Ok(params)
}

/// Write the credentials of a federation of `clients` slots into `dir`: the CA (created
/// unless `ca.crt` + `ca.key` are already there), `server.crt`/`server.key` for the host
/// names (or IP addresses) in `server_names`, and `client_K.crt`/`client_K.key` for every
/// slot that has none yet. Existing client credentials are kept, so a federation can grow.
pub fn issue_credentials(dir: &Path, clients: usize, server_names: &[String]) -> Result<Issued, CertError> {
    std::fs::create_dir_all(dir).map_err(|e| file_error(dir, e))?;
    let mut issued = Issued::default();
    let (ca_cert_file, ca_key_file) = (dir.join(CA_CERT), dir.join(CA_KEY));
    let (ca_key, ca_pem) = if ca_cert_file.exists() && ca_key_file.exists() {
        let key = KeyPair::from_pem(&read(&ca_key_file)?).map_err(|e| file_error(&ca_key_file, e))?;
        (key, read(&ca_cert_file)?)
    } else {
        let key = KeyPair::generate()?;
        let mut params = CertificateParams::new(Vec::<String>::new())?;
        let mut dn = DistinguishedName::new();
        dn.push(DnType::CommonName, "robofl federation CA");
        params.distinguished_name = dn;
        params.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
        params.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
        params.not_before = rcgen::date_time_ymd(2024, 1, 1);
        params.not_after = rcgen::date_time_ymd(2036, 1, 1);
        let cert = params.self_signed(&key)?;
        // The key first: a CA certificate without its key could never issue again.
        write(&ca_key_file, &key.serialize_pem())?;
        write(&ca_cert_file, &cert.pem())?;
        issued.created_ca = true;
        issued.files.extend([ca_key_file.clone(), ca_cert_file.clone()]);
        (key, cert.pem())
    };
    let issuer = Issuer::from_ca_cert_pem(&ca_pem, &ca_key).map_err(|e| file_error(&ca_cert_file, e))?;
    let mut sign = |cn: &str, names: &[String], purpose, cert_file: PathBuf, key_file: PathBuf| {
        let key = KeyPair::generate()?;
        let cert = leaf_params(cn, names, purpose)?.signed_by(&key, &issuer)?;
        write(&key_file, &key.serialize_pem())?;
        write(&cert_file, &cert.pem())?;
        issued.files.extend([key_file, cert_file]);
        Ok::<(), CertError>(())
    };
    if issued.created_ca || !dir.join(SERVER_CERT).exists() {
        sign(
            "robofl-server",
            server_names,
            ExtendedKeyUsagePurpose::ServerAuth,
            dir.join(SERVER_CERT),
            dir.join(SERVER_KEY),
        )?;
    }
    for slot in 0..clients {
        if issued.created_ca || !client_cert_file(dir, slot).exists() {
            sign(
                &format!("{CLIENT_CN_PREFIX}{slot}"),
                &[format!("client-{slot}.robofl")],
                ExtendedKeyUsagePurpose::ClientAuth,
                client_cert_file(dir, slot),
                client_key_file(dir, slot),
            )?;
        }
    }
    Ok(issued)
}

/// The server's TLS: its certificate, and client certificates required, signed by the CA.
pub fn server_tls(ca: &Path, cert: &Path, key: &Path) -> Result<ServerTlsConfig, CertError> {
    Ok(ServerTlsConfig::new()
        .identity(Identity::from_pem(read(cert)?, read(key)?))
        .client_ca_root(Certificate::from_pem(read(ca)?)))
}

/// The server's TLS acceptor, for accepting connections itself (see
/// [`crate::server::counted::tls_incoming`]): its certificate, and client certificates
/// required and verified against the federation's CA; HTTP/2 by ALPN, as gRPC needs.
pub fn server_acceptor(ca: &Path, cert: &Path, key: &Path) -> Result<tokio_rustls::TlsAcceptor, CertError> {
    use rustls::pki_types::pem::PemObject;
    use rustls::pki_types::{CertificateDer, PrivateKeyDer};
    let pem_error = |file: &Path, e: &dyn std::fmt::Display| file_error(file, e);
    let chain: Vec<CertificateDer<'static>> = CertificateDer::pem_slice_iter(read(cert)?.as_bytes())
        .collect::<Result<_, _>>()
        .map_err(|e| pem_error(cert, &e))?;
    let private = PrivateKeyDer::from_pem_slice(read(key)?.as_bytes()).map_err(|e| pem_error(key, &e))?;
    let mut roots = rustls::RootCertStore::empty();
    for c in CertificateDer::pem_slice_iter(read(ca)?.as_bytes()) {
        roots.add(c.map_err(|e| pem_error(ca, &e))?).map_err(|e| pem_error(ca, &e))?;
    }
    // The provider tonic itself uses (ring); aws-lc-rs would bring post-quantum key
    // exchange and a C build.
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let verifier =
        rustls::server::WebPkiClientVerifier::builder_with_provider(Arc::new(roots), provider.clone())
            .build()
            .map_err(|e| pem_error(ca, &e))?;
    let mut config = rustls::ServerConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .map_err(|e| pem_error(cert, &e))?
        .with_client_cert_verifier(verifier)
        .with_single_cert(chain, private)
        .map_err(|e| pem_error(cert, &e))?;
    config.alpn_protocols = vec![b"h2".to_vec()];
    Ok(tokio_rustls::TlsAcceptor::from(Arc::new(config)))
}

/// A client's TLS: the CA it trusts, the name the server's certificate must carry, and the
/// client's own certificate.
pub fn client_tls(
    ca: &Path,
    cert: &Path,
    key: &Path,
    server_name: &str,
) -> Result<ClientTlsConfig, CertError> {
    Ok(ClientTlsConfig::new()
        .ca_certificate(Certificate::from_pem(read(ca)?))
        .identity(Identity::from_pem(read(cert)?, read(key)?))
        .domain_name(server_name))
}

/// The slot a client certificate (DER) names, if its Common Name is `robofl-client-<K>`.
pub fn slot_of_certificate(der: &[u8]) -> Option<usize> {
    let (_, cert) = x509_parser::parse_x509_certificate(der).ok()?;
    let cn = cert.subject().iter_common_name().next()?.as_str().ok()?;
    cn.strip_prefix(CLIENT_CN_PREFIX)?.parse().ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_client_certificate_names_its_slot_and_reissuing_keeps_the_ca() {
        let dir = tempfile::tempdir().unwrap();
        let first = issue_credentials(dir.path(), 2, &["localhost".into()]).unwrap();
        assert!(first.created_ca);
        for slot in 0..2 {
            let pem = std::fs::read_to_string(client_cert_file(dir.path(), slot)).unwrap();
            let der = rustls_pem_der(&pem);
            assert_eq!(slot_of_certificate(&der), Some(slot));
        }
        let server = rustls_pem_der(&std::fs::read_to_string(dir.path().join(SERVER_CERT)).unwrap());
        assert_eq!(slot_of_certificate(&server), None, "the server's certificate holds no slot");
        let ca = std::fs::read(dir.path().join(CA_CERT)).unwrap();
        let client0 = std::fs::read(client_cert_file(dir.path(), 0)).unwrap();
        let grown = issue_credentials(dir.path(), 3, &["localhost".into()]).unwrap();
        assert!(!grown.created_ca);
        assert_eq!(grown.files, vec![client_key_file(dir.path(), 2), client_cert_file(dir.path(), 2)]);
        assert_eq!(std::fs::read(dir.path().join(CA_CERT)).unwrap(), ca);
        assert_eq!(std::fs::read(client_cert_file(dir.path(), 0)).unwrap(), client0);
    }

    fn rustls_pem_der(pem: &str) -> Vec<u8> {
        x509_parser::pem::parse_x509_pem(pem.as_bytes()).unwrap().1.contents
    }
}
