//! API tokens. Only the sha256 of a secret is stored, so a leaked database does not leak
//! working tokens; the secret is shown once, when it is created.

use rand::RngCore;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::{new_id, now_ms, Store, StoreError, StoreResult};

/// What a token may do. `admin` manages tokens and chains, `worker` runs stages, `reader` only
/// reads; every role may read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    Admin,
    Worker,
    Reader,
}

impl Role {
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Admin => "admin",
            Role::Worker => "worker",
            Role::Reader => "reader",
        }
    }

    pub fn parse(s: &str) -> Option<Role> {
        match s {
            "admin" => Some(Role::Admin),
            "worker" => Some(Role::Worker),
            "reader" => Some(Role::Reader),
            _ => None,
        }
    }
}

/// A token as listed: never the secret.
#[derive(Debug, Clone, Serialize, Deserialize, sqlx::FromRow, utoipa::ToSchema)]
pub struct TokenInfo {
    pub id: String,
    pub name: String,
    pub role: String,
    pub created_at: i64,
    pub revoked_at: Option<i64>,
}

/// A freshly created token: the only time the secret exists outside its holder.
#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema)]
pub struct NewToken {
    #[serde(flatten)]
    pub info: TokenInfo,
    pub token: String,
}

/// Who is calling.
#[derive(Debug, Clone)]
pub struct Caller {
    pub token_id: String,
    pub role: Role,
}

pub fn hash_secret(secret: &str) -> String {
    hex::encode(Sha256::digest(secret.as_bytes()))
}

fn generate_secret() -> String {
    generate_key("icod_")
}

/// 256 random bits from the OS, hex, after `prefix` (which tells a person what the secret is).
pub(crate) fn generate_key(prefix: &str) -> String {
    let mut bytes = [0u8; 32];
    rand::rngs::OsRng.fill_bytes(&mut bytes);
    format!("{prefix}{}", hex::encode(bytes))
}

const MAX_NAME: usize = 128;

impl Store {
    pub async fn create_token(&self, name: &str, role: Role) -> StoreResult<NewToken> {
        let name = name.trim();
        if name.is_empty() || name.chars().count() > MAX_NAME {
            return Err(StoreError::Invalid {
                field: "name".into(),
                message: format!("must be 1-{MAX_NAME} characters"),
            });
        }
        let secret = generate_secret();
        let info = self.insert_token(name, role, &secret).await?;
        Ok(NewToken {
            info,
            token: secret,
        })
    }

    async fn insert_token(&self, name: &str, role: Role, secret: &str) -> StoreResult<TokenInfo> {
        let info = TokenInfo {
            id: new_id(),
            name: name.to_string(),
            role: role.as_str().to_string(),
            created_at: now_ms(),
            revoked_at: None,
        };
        let hash = hash_secret(secret);
        sqlx::query(
            "INSERT INTO tokens (id, name, role, hash, created_at) VALUES ($1, $2, $3, $4, $5)",
        )
        .bind(&info.id)
        .bind(&info.name)
        .bind(&info.role)
        .bind(&hash)
        .bind(info.created_at)
        .execute(&self.pool)
        .await?;
        Ok(info)
    }

    pub async fn list_tokens(&self) -> StoreResult<Vec<TokenInfo>> {
        Ok(sqlx::query_as::<_, TokenInfo>(
            "SELECT id, name, role, created_at, revoked_at FROM tokens ORDER BY id",
        )
        .fetch_all(&self.pool)
        .await?)
    }

    /// Revokes a token; revoking twice is not an error (the first revocation time stays).
    pub async fn revoke_token(&self, id: &str) -> StoreResult<TokenInfo> {
        let row = sqlx::query_as::<_, TokenInfo>(
            "UPDATE tokens SET revoked_at = COALESCE(revoked_at, $2) WHERE id = $1
             RETURNING id, name, role, created_at, revoked_at",
        )
        .bind(id)
        .bind(now_ms())
        .fetch_optional(&self.pool)
        .await?;
        row.ok_or_else(|| StoreError::not_found("token", id))
    }

    /// The caller a secret belongs to, if it is a live token.
    pub async fn authenticate(&self, secret: &str) -> StoreResult<Option<Caller>> {
        let row: Option<(String, String)> =
            sqlx::query_as("SELECT id, role FROM tokens WHERE hash = $1 AND revoked_at IS NULL")
                .bind(hash_secret(secret))
                .fetch_optional(&self.pool)
                .await?;
        match row {
            None => Ok(None),
            Some((token_id, role)) => {
                let role = Role::parse(&role)
                    .ok_or_else(|| StoreError::Corrupt(format!("token {token_id} role {role}")))?;
                Ok(Some(Caller { token_id, role }))
            }
        }
    }

    /// Makes sure an admin can get in. With `secret` given (ICOD_ADMIN_TOKEN) that secret is
    /// registered if it is not yet; otherwise, on a database without a live admin token (first
    /// start, even if `icod token create` already made worker tokens), a new admin token is
    /// created and its secret returned, for the caller to print once.
    pub async fn bootstrap_admin(&self, secret: Option<&str>) -> StoreResult<Option<String>> {
        if let Some(secret) = secret {
            let known: Option<(String,)> = sqlx::query_as("SELECT id FROM tokens WHERE hash = $1")
                .bind(hash_secret(secret))
                .fetch_optional(&self.pool)
                .await?;
            if known.is_none() {
                self.insert_token("bootstrap admin (ICOD_ADMIN_TOKEN)", Role::Admin, secret)
                    .await?;
            }
            return Ok(None);
        }
        let (count,): (i64,) = sqlx::query_as(
            "SELECT COUNT(*) FROM tokens WHERE role = 'admin' AND revoked_at IS NULL",
        )
        .fetch_one(&self.pool)
        .await?;
        if count > 0 {
            return Ok(None);
        }
        let token = self.create_token("bootstrap admin", Role::Admin).await?;
        Ok(Some(token.token))
    }
}
