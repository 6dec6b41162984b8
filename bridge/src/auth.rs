//! The access key: every sample and every ping answer carries an
//! HMAC-SHA256 tag over its bytes, so a host without the key can neither
//! drive the arms nor pose as the policy. Zenoh still carries the bytes;
//! TLS (`[bridge.tls]`) keeps them private.

use hmac::{Hmac, Mac};
use sha2::Sha256;

const TAG: usize = 32;
/// Marks a signed sample: the last [`TAG`] bytes are the tag.
const SIGNED: &[u8; 4] = b"SIG1";

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum AuthError {
    #[error("the peer signs with a different access key")]
    WrongKey,
    #[error("the peer sends without an access key, and this bridge requires one")]
    Unsigned,
    #[error(
        "the peer signs with an access key, and this bridge has none (set access_key_file or $FORESIGHT_BRIDGE_KEY)"
    )]
    UnexpectedSignature,
}

#[derive(Clone)]
pub struct AccessKey {
    key: Option<Vec<u8>>,
}

impl std::fmt::Debug for AccessKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(if self.key.is_some() { "AccessKey(set)" } else { "AccessKey(none)" })
    }
}

impl AccessKey {
    pub fn new(key: Option<&str>) -> Self {
        AccessKey { key: key.map(|k| k.as_bytes().to_vec()) }
    }

    fn mac(key: &[u8], bytes: &[u8]) -> [u8; TAG] {
        let mut m = Hmac::<Sha256>::new_from_slice(key).expect("HMAC takes any key length");
        m.update(bytes);
        m.finalize().into_bytes().into()
    }

    /// `bytes` with the mark and tag appended (unchanged without a key).
    pub fn sign(&self, mut bytes: Vec<u8>) -> Vec<u8> {
        if let Some(k) = &self.key {
            bytes.extend_from_slice(SIGNED);
            let tag = Self::mac(k, &bytes);
            bytes.extend_from_slice(&tag);
        }
        bytes
    }

    /// The signed part of `bytes` without mark and tag, or why not.
    pub fn verify<'a>(&self, bytes: &'a [u8]) -> Result<&'a [u8], AuthError> {
        let n = bytes.len();
        let signed = n >= TAG + SIGNED.len() && &bytes[n - TAG - SIGNED.len()..n - TAG] == SIGNED;
        match (&self.key, signed) {
            (None, false) => Ok(bytes),
            (None, true) => Err(AuthError::UnexpectedSignature),
            (Some(_), false) => Err(AuthError::Unsigned),
            (Some(k), true) => {
                let mut m = Hmac::<Sha256>::new_from_slice(k).expect("HMAC takes any key length");
                m.update(&bytes[..n - TAG]);
                m.verify_slice(&bytes[n - TAG..]).map_err(|_| AuthError::WrongKey)?;
                Ok(&bytes[..n - TAG - SIGNED.len()])
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_same_key_passes_and_any_other_is_refused() {
        let ours = AccessKey::new(Some("s3cret"));
        let signed = ours.sign(b"command".to_vec());
        assert_eq!(ours.verify(&signed), Ok(&b"command"[..]));
        assert_eq!(AccessKey::new(Some("guess")).verify(&signed), Err(AuthError::WrongKey));
        assert_eq!(AccessKey::new(None).verify(&signed), Err(AuthError::UnexpectedSignature));
        assert_eq!(ours.verify(b"command"), Err(AuthError::Unsigned));
        let mut tampered = signed.clone();
        tampered[0] ^= 1;
        assert_eq!(ours.verify(&tampered), Err(AuthError::WrongKey));
        let open = AccessKey::new(None);
        assert_eq!(open.verify(&open.sign(b"x".to_vec())), Ok(&b"x"[..]));
    }
}
