//! Tenants and their API keys. Keys are kept only as SHA-256 digests and compared in
//! constant time; no key is ever logged.
use crate::config::{Settings, TenantConfig};
use crate::error::ServiceError;
use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;

pub const DEV_TENANT: &str = "dev";
pub const DEV_KEY: &str = "dev-key";

#[derive(Debug, Clone, PartialEq)]
pub struct Tenant {
    pub id: String,
    pub max_open_episodes: u32,
    pub admin: bool,
    /// See `TenantConfig::requests_per_s` and `max_concurrent_decisions`.
    pub requests_per_s: Option<f64>,
    pub max_concurrent_decisions: Option<u32>,
}

struct Entry {
    tenant: Tenant,
    key_digest: [u8; 32],
}

pub struct TenantRegistry {
    entries: Vec<Entry>,
    /// True when the built-in development tenant is in use.
    pub development: bool,
}

impl std::fmt::Debug for TenantRegistry {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TenantRegistry")
            .field(
                "tenants",
                &self
                    .entries
                    .iter()
                    .map(|e| &e.tenant.id)
                    .collect::<Vec<_>>(),
            )
            .field("development", &self.development)
            .finish()
    }
}

fn digest(key: &str) -> [u8; 32] {
    Sha256::digest(key.as_bytes()).into()
}

impl TenantRegistry {
    /// Builds the registry. With no tenants configured, a development tenant is used, but only
    /// when every listening address is loopback.
    pub fn from_settings(
        settings: &Settings,
        env: &dyn Fn(&str) -> Option<String>,
    ) -> Result<Self, String> {
        if settings.tenants.is_empty() {
            let loopback =
                settings.grpc_addr.ip().is_loopback() && settings.http_addr.ip().is_loopback();
            if !loopback {
                return Err(
                    "no [[tenants]] configured and the server listens on a non-loopback address; \
                     refusing to start without tenants"
                        .into(),
                );
            }
            return Ok(Self {
                entries: vec![Entry {
                    tenant: Tenant {
                        id: DEV_TENANT.into(),
                        max_open_episodes: settings.max_open_episodes_per_tenant,
                        admin: true,
                        requests_per_s: None,
                        max_concurrent_decisions: None,
                    },
                    key_digest: digest(DEV_KEY),
                }],
                development: true,
            });
        }
        let mut entries = Vec::with_capacity(settings.tenants.len());
        for t in &settings.tenants {
            entries.push(Entry {
                tenant: Tenant {
                    id: t.id.clone(),
                    max_open_episodes: t
                        .max_open_episodes
                        .unwrap_or(settings.max_open_episodes_per_tenant),
                    admin: t.admin,
                    requests_per_s: t.requests_per_s,
                    max_concurrent_decisions: t.max_concurrent_decisions,
                },
                key_digest: tenant_digest(t, env)?,
            });
        }
        Ok(Self {
            entries,
            development: false,
        })
    }

    /// Resolves an `authorization` header value (`Bearer <key>`) to its tenant.
    pub fn authenticate(&self, authorization: Option<&str>) -> Result<Tenant, ServiceError> {
        let header = authorization.ok_or_else(|| {
            ServiceError::Unauthenticated("missing authorization: Bearer <key>".into())
        })?;
        let key = header
            .strip_prefix("Bearer ")
            .or_else(|| header.strip_prefix("bearer "))
            .map(str::trim)
            .filter(|k| !k.is_empty())
            .ok_or_else(|| {
                ServiceError::Unauthenticated("authorization must be `Bearer <key>`".into())
            })?;
        let presented = digest(key);
        // Compare against every entry so timing does not reveal which tenant matched.
        let mut found = None;
        for entry in &self.entries {
            if bool::from(entry.key_digest.ct_eq(&presented)) {
                found = Some(entry.tenant.clone());
            }
        }
        found.ok_or_else(|| ServiceError::Unauthenticated("unknown API key".into()))
    }

    pub fn get(&self, id: &str) -> Option<&Tenant> {
        self.entries.iter().map(|e| &e.tenant).find(|t| t.id == id)
    }
}

fn tenant_digest(
    t: &TenantConfig,
    env: &dyn Fn(&str) -> Option<String>,
) -> Result<[u8; 32], String> {
    if let Some(hex_digest) = &t.api_key_sha256 {
        let bytes = hex::decode(hex_digest.trim())
            .map_err(|_| format!("tenant {}: api_key_sha256 is not hex", t.id))?;
        return bytes
            .try_into()
            .map_err(|_| format!("tenant {}: api_key_sha256 must be 32 bytes", t.id));
    }
    match &t.api_key_env {
        Some(var) => match env(var) {
            Some(key) if !key.is_empty() => Ok(digest(&key)),
            _ => Err(format!(
                "tenant {}: environment variable {var} (api_key_env) is not set",
                t.id
            )),
        },
        None => Err(format!("tenant {}: no key configured", t.id)),
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn settings_with(tenants: Vec<TenantConfig>) -> Settings {
        Settings {
            tenants,
            ..Settings::default()
        }
    }

    #[test]
    fn development_tenant_only_on_loopback() {
        let reg = TenantRegistry::from_settings(&Settings::default(), &|_| None).unwrap();
        assert!(reg.development);
        assert_eq!(reg.authenticate(Some("Bearer dev-key")).unwrap().id, "dev");
        let s = Settings {
            http_addr: "0.0.0.0:8080".parse().unwrap(),
            ..Settings::default()
        };
        assert!(TenantRegistry::from_settings(&s, &|_| None).is_err());
    }

    #[test]
    fn keys_by_digest_and_env() {
        let s = settings_with(vec![
            TenantConfig {
                id: "a".into(),
                api_key_sha256: Some(hex::encode(digest("key-a"))),
                api_key_env: None,
                max_open_episodes: Some(3),
                admin: false,
                daily_usd: None,
                daily_tokens: None,
                total_usd: None,
                total_tokens: None,
                requests_per_s: None,
                max_concurrent_decisions: None,
            },
            TenantConfig {
                id: "b".into(),
                api_key_sha256: None,
                api_key_env: Some("B_KEY".into()),
                max_open_episodes: None,
                admin: true,
                daily_usd: None,
                daily_tokens: None,
                total_usd: None,
                total_tokens: None,
                requests_per_s: None,
                max_concurrent_decisions: None,
            },
        ]);
        let reg =
            TenantRegistry::from_settings(&s, &|v| (v == "B_KEY").then(|| "key-b".into())).unwrap();
        assert_eq!(reg.authenticate(Some("Bearer key-a")).unwrap().id, "a");
        assert_eq!(reg.authenticate(Some("Bearer key-b")).unwrap().id, "b");
        assert!(matches!(
            reg.authenticate(Some("Bearer nope")),
            Err(ServiceError::Unauthenticated(_))
        ));
        assert!(reg.authenticate(None).is_err());
        assert!(reg.authenticate(Some("key-a")).is_err());
        assert!(TenantRegistry::from_settings(&s, &|_| None).is_err());
    }
}
